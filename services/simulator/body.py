"""Segment orientations and sensor positions of one arm, from the truth joint angles.

Frames as docs/architecture.md: the body frame B has X = horizontal facing direction, Y = up,
Z = X × Y = right; in the calibration pose every segment frame equals B. The upper arm hangs in
B (plus an optional slight shoulder sway); the forearm is `R_EA(forearm) = R_EA(upper) * R_rel`
with `R_rel = Rz(flexion) Rx(0) Ry(pronation)` (intrinsic Z-X'-Y'', schemas.joints elbow), and
for the left arm the mirrored `P R_rel P`, `P = diag(1, 1, -1)`, so both sides read alike.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from services.simulator.protocol_table4 import Protocol

UPPER_ARM_LENGTH_M = 0.30
FOREARM_LENGTH_M = 0.26
# Sensors sit in the lower third of each segment (elastic bands near the elbow and the wrist).
UPPER_SENSOR_M = 0.22
FOREARM_SENSOR_M = 0.19
SHOULDER_HEIGHT_M = 1.40
SHOULDER_HALF_WIDTH_M = 0.18

_P = np.diag([1.0, 1.0, -1.0])


def body_frame(heading_rad: float) -> Rotation:
    """R_EB for a body facing `heading_rad` (counter-clockwise from east) in ENU."""
    c, s = np.cos(heading_rad), np.sin(heading_rad)
    facing = np.array([c, s, 0.0])
    up = np.array([0.0, 0.0, 1.0])
    right = np.cross(facing, up)
    return Rotation.from_matrix(np.column_stack([facing, up, right]))


def relative_rotation(*, flexion_rad: np.ndarray, pronation_rad: np.ndarray, arm: str) -> Rotation:
    """Elbow R_rel (N,) from flexion/pronation (N,) rad; left arm mirrored as `P R_rel P`."""
    zeros = np.zeros_like(flexion_rad)
    r = Rotation.from_euler("ZXY", np.column_stack([flexion_rad, zeros, pronation_rad]))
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
        r_fore = r_upper * relative_rotation(flexion_rad=flex, pronation_rad=pron, arm=self.arm)
        return r_upper, r_fore

    def shoulder_position(self) -> np.ndarray:
        """(3,) m ENU: shoulder centre of this arm (fixed: the trunk does not move)."""
        side = 1.0 if self.arm == "right" else -1.0
        return self.r_eb.apply([0.0, SHOULDER_HEIGHT_M, side * SHOULDER_HALF_WIDTH_M])

    def positions(
        self, r_upper: Rotation, r_fore: Rotation
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(upper sensor, elbow, forearm sensor) positions, each (N, 3) m ENU."""
        shoulder = self.shoulder_position()
        p_upper = shoulder + r_upper.apply([0.0, -UPPER_SENSOR_M, 0.0])
        elbow = shoulder + r_upper.apply([0.0, -UPPER_ARM_LENGTH_M, 0.0])
        p_fore = elbow + r_fore.apply([0.0, -FOREARM_SENSOR_M, 0.0])
        return p_upper, elbow, p_fore
