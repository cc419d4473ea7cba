"""Replay planning (pure core): which recorded messages to send, to which keys, and when.

`--from raw` sends the ingest streams (imu, quat, euler batches and unit status), so fusion and
everything after it recompute; `--from orientation` sends the bed segment batches, so kinematics
recomputes. Timing follows the recorder's receive times (publish_time), i.e. the arrival pattern
of the original session, divided by `speed`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from schemas import batches, bundles, keys

SOURCES = ("raw", "orientation")
_RAW_LEAVES = {"imu", "quat", "euler"}
_UNIT_BUILDERS: dict[str, Callable[..., str]] = {
    "imu": keys.unit_imu,
    "quat": keys.unit_device_quat,
    "euler": keys.unit_device_euler,
    "orientation": keys.unit_orientation,
}
_BED_BUILDERS: dict[str, Callable[..., str]] = {
    "segment": keys.bed_segment,
    "joint": keys.bed_joint,
}
_BED_LEAVES: dict[str, Callable[[str, str], str]] = {
    "calibration": keys.bed_calibration,
    "analytics": keys.bed_analytics,
    "event": keys.bed_event,
    "summary": keys.bed_summary,
    "command": keys.session_command,
}


def selects(topic: str, source: str) -> bool:
    """Whether a recorded topic is replayed for `source` (raw or orientation)."""
    try:
        p = keys.parse(topic)
    except ValueError:
        return False  # viewer channels and anything else
    if source == "raw":
        return p["scope"] == "unit" and (
            ("sensor" in p and p["leaf"] in _RAW_LEAVES)
            or ("sensor" not in p and p["leaf"] == "status")
        )
    if source == "orientation":
        return p["scope"] == "bed" and p.get("leaf") == "segment" and "name" in p
    raise ValueError(f"unknown replay source {source!r}; one of {', '.join(SOURCES)}")


def retarget(topic: str, site: str | None) -> str:
    """The same key for another site, rebuilt through schemas.keys (None: unchanged)."""
    if site is None:
        return topic
    p = keys.parse(topic)
    if p["site"] == site:
        return topic
    scope, leaf = p["scope"], p.get("leaf", "")
    if scope == "unit":
        if "sensor" in p and leaf in _UNIT_BUILDERS:
            return _UNIT_BUILDERS[leaf](site, p["unit"], p["sensor"])
        if leaf == "status":
            return keys.unit_status(site, p["unit"])
    elif scope == "bed":
        if leaf in _BED_BUILDERS and "name" in p:
            return _BED_BUILDERS[leaf](site, p["bed"], p["name"])
        if leaf in _BED_LEAVES:
            return _BED_LEAVES[leaf](site, p["bed"])
    elif scope == "health":
        return keys.health(site, p["service"], p["instance"])
    raise ValueError(f"cannot retarget key {topic!r}")


@dataclass(frozen=True)
class WireMessage:
    key: str
    payload: bytes
    time_ns: int  # when it was received in the original session (the send schedule)


def to_wire_all(topics: list[str], datas: list[bytes], times_ns: list[int]) -> list[WireMessage]:
    """Where, how and when a recording's messages go back on the bus: a stream's samples in
    bundles on their stage's data key (instance `replay`, `schemas.keys.data`), in the order and
    at the times they first came: a
    recorded stream batch (one message per topic and chunk) is split back by each sample's
    arrival time (raw: its host receive time `t_host_ns`; segments: `t_ns`), and the samples of
    every stream that arrived at one instant travel as one bundle, as in the session (a unit's
    sensors, which came in one datagram, reach fusion and kinematics together). JSON goes as
    recorded, at its receive time. The result is sorted by time, file order among equals.
    Raises BatchDecodeError for a batch that does not decode."""
    out: list[tuple[int, int, WireMessage]] = []
    groups: dict[tuple[str, int], list] = {}  # (key, arrival ns) -> [order, streams]
    for order, (topic, data, t) in enumerate(zip(topics, datas, times_ns, strict=True)):
        p = keys.parse(topic)
        if p["scope"] == "unit" and "sensor" in p and p["leaf"] in _RAW_LEAVES:
            stage, owner, name, field = "raw", p["unit"], p["sensor"], "t_host_ns"
        elif p["scope"] == "bed" and p.get("leaf") == "segment" and "name" in p:
            stage, owner, name, field = "segment", p["bed"], p["name"], "t_ns"
        else:
            out.append((t, order, WireMessage(topic, data, t)))
            continue
        kind, arr = batches.decode(data)
        key = keys.data(p["site"], stage, "replay")
        arrival = arr[field]
        cuts = np.flatnonzero(arrival[1:] != arrival[:-1]) + 1
        for part in np.split(arr, cuts) if len(arr) else ():
            g = groups.setdefault((key, int(part[field][0])), [order, []])
            g[1].append(bundles.Stream(kind, owner, name, part))
    for (key, t), (order, streams) in groups.items():
        out.append((t, order, WireMessage(key, bundles.encode_streams(streams), t)))
    out.sort(key=lambda x: (x[0], x[1]))
    return [m for _, _, m in out]


def parse_speed(text: str) -> float | None:
    """`1`, `4`, `0.5` -> factor; `max` -> None (as fast as possible)."""
    if text.strip().lower() == "max":
        return None
    try:
        v = float(text)
    except ValueError:
        raise ValueError(f"speed must be a number > 0 or 'max', not {text!r}") from None
    if not v > 0 or v != v or v == float("inf"):
        raise ValueError(f"speed must be a number > 0 or 'max', not {text!r}")
    return v


def schedule(times_ns: np.ndarray, *, speed: float | None) -> np.ndarray:
    """Send offsets in seconds from the replay start, (N,) non-decreasing.

    times_ns: (N,) original receive times (ns), in file order; a time that goes backwards
    (another stream's batch written later) is sent right after its predecessor."""
    t = np.maximum.accumulate(np.asarray(times_ns, dtype=np.int64)) if len(times_ns) else times_ns
    if speed is None or not len(t):
        return np.zeros(len(t))
    return (t - t[0]) * 1e-9 / speed


def progress_bar(done: int, total: int, *, elapsed_s: float, span_s: float, width: int = 30) -> str:
    """One line: `[######......]  42%  12.3/30.0 s  1234/2900 msgs`."""
    frac = done / total if total else 1.0
    fill = round(frac * width)
    return (
        f"[{'#' * fill}{'.' * (width - fill)}] {frac * 100:3.0f}%  "
        f"{elapsed_s:6.1f}/{span_s:.1f} s  {done}/{total} msgs"
    )
