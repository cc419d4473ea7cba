"""The demo's progress line: the newest joint angles per bed out of kinematics' joint bundles."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from schemas import keys
from schemas.batches import IMU, JOINT, SEGMENT
from schemas.messages import Analytics, MotionAnalytics
from services.supervisor.demo import Progress
from tests.bundles_support import bundle

SITE = "demo"


@dataclass
class _Payload:
    data: bytes

    def to_bytes(self) -> bytes:
        return self.data


@dataclass
class _Sample:
    """What the Zenoh callback hands over: key_expr and payload.to_bytes()."""

    key_expr: str
    payload: _Payload


def sample(key: str, data: bytes) -> _Sample:
    return _Sample(key, _Payload(data))


def joints(deg: list[list[float]]) -> np.ndarray:
    x = JOINT.empty(len(deg))
    x["t_ns"] = np.arange(len(deg))
    x["angles"] = np.radians(np.array(deg, dtype=float))
    return x


def shown(p: Progress) -> dict:
    """The progress angles to 1e-9° (degrees from radians and back)."""
    return {b: {c: round(v, 9) for c, v in cols.items()} for b, cols in p.angles.items()}


def test_the_newest_angles_of_every_bed_of_a_joint_bundle() -> None:
    p = Progress()
    assert p.line() == "waiting for joint angles..."
    key = keys.data(SITE, "joint", "0")
    p.on_sample(
        sample(
            key,
            bundle(
                [
                    (JOINT, "bed-1", "right_elbow", joints([[10, 20, 0], [45.5, -30, 0]])),
                    (JOINT, "bed-2", "left_elbow", joints([[90, 5, 0]])),
                ]
            ),
        )
    )
    assert shown(p) == {
        "bed-1": {"right_elbow_flexion_deg": 45.5, "right_forearm_pronation_deg": -30.0},
        "bed-2": {"left_elbow_flexion_deg": 90.0, "left_forearm_pronation_deg": 5.0},
    }
    # A later bundle with one bed replaces that bed's values only.
    p.on_sample(sample(key, bundle([(JOINT, "bed-2", "left_elbow", joints([[12, 1, 0]]))])))
    assert shown(p)["bed-2"]["left_elbow_flexion_deg"] == 12.0
    assert shown(p)["bed-1"]["right_elbow_flexion_deg"] == 45.5
    a = Analytics(
        site=SITE,
        bed="bed-1",
        t_ns=1,
        joint="right_elbow",
        motions=[
            MotionAnalytics(
                column="right_elbow_flexion_deg",
                min_deg=0,
                max_deg=95,
                peak_velocity_deg_s=80.0,
                counts={"flexion_90": 2, "flexion_max": 1},
            )
        ],
    )
    p.on_sample(sample(keys.bed_analytics(SITE, "bed-1"), a.to_bytes()))
    p.on_sample(sample(keys.health(SITE, "kinematics", "0"), b"{}"))
    line = p.line()
    assert line.startswith("bed-1: ") and "flexion   45.5°" in line and "reps 2/1/0" in line
    assert " | bed-2: " in line and p.health == {"kinematics"}


def test_what_it_cannot_show_is_skipped() -> None:
    p = Progress()
    key = keys.data(SITE, "joint", "0")
    good = (JOINT, "bed-1", "right_elbow", joints([[33, 4, 0]]))
    p.on_sample(sample(key, b"junk"))  # not a bundle
    p.on_sample(sample(key, bundle([good])[:-3]))  # truncated: refused whole
    assert p.angles == {}
    # A stream of another kind in a joint bundle is passed over, the joints still shown.
    p.on_sample(sample(key, bundle([(IMU, "u1", 0, IMU.empty(2)), good])))
    assert shown(p) == {
        "bed-1": {"right_elbow_flexion_deg": 33.0, "right_forearm_pronation_deg": 4.0}
    }
    # Segment bundles are not angles.
    seg = SEGMENT.empty(1)
    seg["quat"] = (1, 0, 0, 0)
    p.on_sample(
        sample(keys.data(SITE, "segment", "0"), bundle([(SEGMENT, "bed-9", "thorax", seg)]))
    )
    assert set(p.angles) == {"bed-1"}
