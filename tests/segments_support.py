"""Segment orientations of a hinge as kinematics receives them, for the functional calibration
tests that feed its engine or bed directly."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
from scipy.spatial.transform import Rotation

from schemas.batches import FLAG_CALIBRATED, SEGMENT
from schemas.messages import Calibration
from schemas.quat import from_rotation, to_rotation
from services.kinematics.pipeline import BedKinematics


def hinge_segment_feed(
    t: np.ndarray, q_rel: np.ndarray, *, proximal: str, distal: str, flags: int, n: int = 6
) -> Iterator[list[tuple[str, np.ndarray]]]:
    """`proximal` and `distal` `SEGMENT` batches of `n` samples each at `t` (ns), the proximal
    segment still at 30° heading, the distal one `q_rel` (N, 4) in it; one [(segment, batch)]
    per batch round."""
    base = Rotation.from_euler("z", 30, degrees=True)
    segs = {
        proximal: np.tile(from_rotation(base), (len(t), 1)),
        distal: from_rotation(base * to_rotation(q_rel)),
    }
    for k in range(0, len(t), n):
        out = []
        for name, q in segs.items():
            x = SEGMENT.empty(len(t[k : k + n]))
            x["t_ns"], x["quat"], x["flags"] = t[k : k + n], q[k : k + n], flags
            out.append((name, x))
        yield out


def live_functional_messages(
    t: np.ndarray, q_rel: np.ndarray, *, proximal: str, distal: str
) -> tuple[BedKinematics, list[Calibration]]:
    """A fresh bed's live pipeline fed `hinge_segment_feed` (calibrated segments), and the
    functional calibrations (accepted or withdrawn) it published, attempted after every round
    as the engine does."""
    bed = BedKinematics(site="s", bed="b")
    cals: list[Calibration] = []
    for batches in hinge_segment_feed(
        t, q_rel, proximal=proximal, distal=distal, flags=FLAG_CALIBRATED
    ):
        for name, x in batches:
            bed.push(name, x, now_ns=0)
        bed.process(now_ns=0)
        cals += bed.try_functional(news_only=True)
    return bed, cals
