"""What the viewer shows of each sample (pure: keys and payloads in, `Scene` calls out)."""

from __future__ import annotations

import logging

import numpy as np

from schemas import bundles, keys
from schemas.batches import JOINT, SEGMENT, decode
from schemas.errors import KinestreamError
from schemas.messages import Analytics, Calibration, SessionEvent, from_bytes
from services.viewer.scene import Scene

log = logging.getLogger("kinestream.viewer")
_BATCH_LEAVES = {"segment": SEGMENT, "joint": JOINT}
_MESSAGES = {
    "analytics": (Analytics, "on_analytics"),
    "calibration": (Calibration, "on_calibration"),
    "event": (SessionEvent, "on_event"),
}


def process(
    scene: Scene, items: list[tuple[str, bytes]], *, only: str | None = None, sites: bool = False
) -> dict[str, int]:
    """Show a list of samples: segment and joint bundles (`keys.data`; of bed `only`, or all),
    a bed's JSON messages. Batches of one stream are joined first, so a backlog costs one
    rerun call per stream instead of one per batch (rerun's per-call overhead dominates).
    `sites`: several sites in one view (the cloud), each bed shown as `<site>/<bed>` (bed ids
    repeat across sites). Returns counts: shown, ignored (keys the viewer does not show),
    errors."""
    out = {"shown": 0, "ignored": 0, "errors": 0}
    batches: dict[object, tuple[str, str, str, list[np.ndarray]]] = {}

    def failed(key: str, err: Exception) -> None:
        out["errors"] += 1
        if out["errors"] <= 3:  # a flood of bad samples must not flood the log
            log.warning("cannot show %s: %s", key, err)

    for key, payload in items:
        try:
            parts = keys.parse(key)
            bed, leaf, name = parts.get("bed"), parts.get("leaf"), parts.get("name", "")
            at = f"{parts['site']}/" if sites else ""
            bed = at + bed if bed is not None else None
            if parts["scope"] == "data" and parts["stage"] in _BATCH_LEAVES:
                leaf, kind = parts["stage"], _BATCH_LEAVES[parts["stage"]]
                for s in bundles.decode_streams(payload):
                    if s.kind is kind and (only is None or s.owner == only):
                        k = (at + s.owner, leaf, s.name)
                        batches.setdefault(k, (*k, []))[3].append(s.samples)
                out["shown"] += 1
            elif bed is None:
                out["ignored"] += 1
            elif leaf in _BATCH_LEAVES and name:
                arr = decode(payload, expect=_BATCH_LEAVES[leaf])[1]
                batches.setdefault(key, (bed, leaf, name, []))[3].append(arr)
                out["shown"] += 1
            elif leaf in _MESSAGES:
                model, handler = _MESSAGES[leaf]
                getattr(scene, handler)(bed, from_bytes(model, payload))
                out["shown"] += 1
            else:
                out["ignored"] += 1
        except (KinestreamError, ValueError) as err:
            failed(key, err)
    for key, (bed, leaf, name, arrs) in batches.items():
        arr = np.concatenate(arrs) if len(arrs) > 1 else arrs[0]
        try:
            if leaf == "segment":
                scene.on_segment(bed, name, arr["t_ns"], arr["quat"])
            else:
                scene.on_joint(bed, name, arr["t_ns"], arr["angles"])
        except (KinestreamError, ValueError) as err:
            failed(key, err)
    return out
