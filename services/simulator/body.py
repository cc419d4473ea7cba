"""Segment orientations and sensor positions of one arm, from the truth joint angles.

Frames as docs/architecture.md: the body frame B has X = horizontal facing direction, Y = up,
Z = X × Y = right; in the calibration pose every segment frame equals B. The upper arm hangs in
B (plus an optional slight shoulder sway); the forearm is `R_EA(forearm) = R_EA(upper) * R_rel`
with `R_rel = Rz(flexion) Rx(0) Ry(pronation)` (intrinsic Z-X'-Y'', schemas.joints elbow), and
for the left arm the mirrored `P R_rel P`, `P = diag(1, 1, -1)`, so both sides read alike.

Other joints (`joint` = "knee", "wrist", "shoulder"; for their functional calibration) use the
same model on their own two segments (`schemas.joints`): the protocol's first angle is the
joint's hinge motion, its second the joint's motion in `SECOND_MOTION`, placed into the joint's
Euler sequence with their catalogue signs; `GEOMETRY` places the pivot, joint centre and
sensors.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from schemas.joints import JOINTS
from services.simulator.protocol_table4 import Protocol

UPPER_ARM_LENGTH_M = 0.30
FOREARM_LENGTH_M = 0.26
# Sensors sit in the lower third of each segment (elastic bands near the elbow and the wrist).
UPPER_SENSOR_M = 0.22
FOREARM_SENSOR_M = 0.19
SHOULDER_HEIGHT_M = 1.40
SHOULDER_HALF_WIDTH_M = 0.18

_P = np.diag([1.0, 1.0, -1.0])


def body_frame_facing(heading_rad: float) -> Rotation:
    """R_EB for a body facing `heading_rad` (counter-clockwise from east) in ENU."""
    c, s = np.cos(heading_rad), np.sin(heading_rad)
    facing = np.array([c, s, 0.0])
    up = np.array([0.0, 0.0, 1.0])
    right = np.cross(facing, up)
    return Rotation.from_matrix(np.column_stack([facing, up, right]))


# Which of the joint's catalogue motions the protocol's second angle drives.
SECOND_MOTION = {"elbow": 1, "knee": 1, "wrist": 1, "shoulder": 2}


@dataclass(frozen=True)
class Geometry:
    """Where a two-segment chain sits, metres, in B for the right side (Z mirrored on the
    left): `pivot` the proximal segment's fixed point; in the proximal frame `joint` the joint
    centre and `proximal_sensor`; in the distal frame `distal_sensor` from the joint centre."""

    pivot: tuple[float, float, float]
    joint: tuple[float, float, float]
    proximal_sensor: tuple[float, float, float]
    distal_sensor: tuple[float, float, float]


GEOMETRY = {
    "elbow": Geometry(
        (0.0, SHOULDER_HEIGHT_M, SHOULDER_HALF_WIDTH_M),
        (0.0, -UPPER_ARM_LENGTH_M, 0.0),
        (0.0, -UPPER_SENSOR_M, 0.0),
        (0.0, -FOREARM_SENSOR_M, 0.0),
    ),
    # Standing knee curls: the thigh hangs from the hip, sensors on thigh and shank.
    "knee": Geometry((0.0, 0.92, 0.09), (0.0, -0.44, 0.0), (0.0, -0.30, 0.0), (0.0, -0.25, 0.0)),
    # The forearm hangs from the elbow, the sensor on the back of the hand.
    "wrist": Geometry((0.0, 1.10, 0.20), (0.0, -0.26, 0.0), (0.0, -0.19, 0.0), (0.0, -0.07, 0.0)),
    # The thorax pivots at the lumbar spine; its sensor on the sternum.
    "shoulder": Geometry(
        (0.0, 1.00, 0.0), (0.0, 0.40, SHOULDER_HALF_WIDTH_M), (0.1, 0.30, 0.0), (0.0, -0.22, 0.0)
    ),
}


def relative_rotation(
    *, flexion_rad: np.ndarray, pronation_rad: np.ndarray, arm: str, joint: str = "elbow"
) -> Rotation:
    """R_rel (N,) of `joint` from its hinge angle and second angle (N,) rad (the elbow's flexion
    and pronation); left side mirrored as `P R_rel P`."""
    j = JOINTS[joint]
    e = np.zeros((len(np.atleast_1d(flexion_rad)), 3))
    for m, v in ((j.motions[0], flexion_rad), (j.motions[SECOND_MOTION[joint]], pronation_rad)):
        e[:, m.index] = m.sign * np.asarray(v)
    r = Rotation.from_euler(j.sequence, e)
    if arm == "right":
        return r
    return Rotation.from_matrix(_P @ r.as_matrix() @ _P)


@dataclass
class ArmModel:
    """Evaluates segment orientations and sensor positions of one arm at any true time.

    `r_eb` body frame in ENU; `sway_rad` (3,) amplitude of the upper arm's small rotation about
    B's X, Y, Z; `sway_hz` (3,) and `sway_phase` (3,) its sinusoids; positions in metres, ENU,
    relative to the floor point under the body's centre.
    """

    protocol: Protocol
    arm: str
    r_eb: Rotation
    sway_rad: np.ndarray
    sway_hz: np.ndarray
    sway_phase: np.ndarray
    joint: str = "elbow"
    geometry: Geometry = field(init=False)

    def __post_init__(self) -> None:
        self.geometry = GEOMETRY[self.joint]

    def angles_rad(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        f, p = self.protocol.angles(t_s)
        return np.deg2rad(f), np.deg2rad(p)

    def sway(self, t_s: np.ndarray) -> Rotation:
        """Upper arm orientation in B (N,): zero while the patient is deliberately still."""
        env = self.protocol.sway_envelope(t_s)
        rv = (
            env[:, None]
            * self.sway_rad
            * np.sin(2 * np.pi * self.sway_hz * t_s[:, None] + self.sway_phase)
        )
        return Rotation.from_rotvec(rv)

    def segment_rotations(self, t_s: np.ndarray) -> tuple[Rotation, Rotation]:
        """(R_EA upper arm, R_EA forearm), each (N,), at true times `t_s` (N,) s."""
        t_s = np.asarray(t_s, dtype=np.float64)
        flex, pron = self.angles_rad(t_s)
        r_upper = self.r_eb * self.sway(t_s)
        r_fore = r_upper * relative_rotation(
            flexion_rad=flex, pronation_rad=pron, arm=self.arm, joint=self.joint
        )
        return r_upper, r_fore

    def _side(self, v: tuple[float, float, float]) -> np.ndarray:
        return np.array([v[0], v[1], v[2] if self.arm == "right" else -v[2]])

    def shoulder_position(self) -> np.ndarray:
        """(3,) m ENU: the chain's fixed pivot (the elbow's: this arm's shoulder centre; fixed,
        the trunk does not move)."""
        return self.r_eb.apply(self._side(self.geometry.pivot))

    def positions(
        self, r_upper: Rotation, r_fore: Rotation
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(proximal sensor, joint centre, distal sensor) positions, each (N, 3) m ENU (the
        elbow's: upper-arm sensor, elbow, forearm sensor)."""
        g = self.geometry
        pivot = self.shoulder_position()
        p_upper = pivot + r_upper.apply(self._side(g.proximal_sensor))
        elbow = pivot + r_upper.apply(self._side(g.joint))
        p_fore = elbow + r_fore.apply(self._side(g.distal_sensor))
        return p_upper, elbow, p_fore
