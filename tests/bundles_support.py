"""Test helpers for the live-data bundles (`schemas.bundles`, `schemas.keys.data`).

The services exchange one bundle per ingest drain, fusion pass or kinematics pass; tests often
think in one batch of one stream. These wrap such a batch into a bundle, and take bundles
apart again into per-stream arrays, so a test reads as what it checks.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable

import numpy as np

from schemas import bundles, keys
from schemas.batches import BatchKind

Streams = Iterable[tuple[BatchKind, str, str | int, np.ndarray]]


def bundle(streams: Streams) -> bytes:
    """One bundle of (kind, owner, name, samples) streams, in order (empty ones left out)."""
    w = bundles.BundleWriter()
    for kind, owner, name, samples in streams:
        w.add(kind, owner, str(name), samples)
    return w.finish()


def one(kind: BatchKind, owner: str, name: str | int, samples: np.ndarray) -> bytes:
    """A bundle of one stream: one batch of one unit sensor, bed segment or bed joint."""
    return bundle([(kind, owner, name, samples)])


def streams(payload: bytes) -> list[tuple[BatchKind, str, str, np.ndarray]]:
    """A bundle as (kind, owner, name, samples), in order."""
    return [(s.kind, s.owner, s.name, s.samples) for s in bundles.decode_streams(payload)]


def joined(payloads: Iterable[bytes], *, kind: BatchKind | None = None) -> dict:
    """The samples of every stream over several bundles, concatenated per (owner, name)
    (streams of another kind than `kind`, if given, raise: a bundle carries one stage)."""
    parts: dict[tuple[str, str], list[np.ndarray]] = defaultdict(list)
    for p in payloads:
        for s in bundles.decode_streams(p):
            if kind is not None and s.kind is not kind:
                raise AssertionError(f"a {s.kind.name} stream where {kind.name} was expected")
            parts[(s.owner, s.name)].append(s.samples)
    return {k: np.concatenate(v) for k, v in parts.items()}


_TOPIC = {
    "orientation": keys.unit_orientation,
    "segment": keys.bed_segment,
    "joint": keys.bed_joint,
}


def topic(site: str, stage: str, s: bundles.Stream) -> str:
    """The per-stream topic a stream of a `stage` bundle is recorded under."""
    if stage == "raw":
        return keys.raw_stream_topic(site, s.kind.name, s.owner, s.name)
    return _TOPIC[stage](site, s.owner, s.name)


def per_stream(key: str, payload: bytes) -> list[tuple[str, np.ndarray]]:
    """A bundle published on a data key (`keys.data`) as (per-stream topic, samples)."""
    p = keys.parse(key)
    if p["scope"] != "data":
        raise ValueError(f"not a data key: {key!r}")
    return [(topic(p["site"], p["stage"], s), s.samples) for s in bundles.decode_streams(payload)]
