"""Live-view geometry (paper stage 5), pure numpy: a stick figure per bed from segment orientations.

Segment orientations arrive as `R_EA` (segment ISB frame -> ENU, docs/architecture.md). Each limb
is a chain hanging from a fixed body point (shoulder, hip); every segment points from its
proximal end along `-Y_A` (the ISB Y axis points towards proximal), except the foot which points
anterior (`+X_A`), so in the calibration pose the arm hangs straight down.

Display frame (rerun, Z up): each bed's patient is turned to face the camera (-Y) and the beds
stand side by side along X. The turn is the patient's heading in ENU, taken from the first
orientation seen (the calibration pose), so the true compass direction does not matter.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from schemas.joints import AXIAL_SEGMENTS, SIDES
from schemas.quat import to_rotation

# Body frame B (X anterior, Y up, Z right) points of the static torso, metres, origin between
# the shoulders.
BODY_POINTS: dict[str, tuple[float, float, float]] = {
    "neck": (0.0, 0.0, 0.0),
    "head": (0.0, 0.27, 0.0),
    "pelvis": (0.0, -0.52, 0.0),
    "right_shoulder": (0.0, 0.0, 0.19),
    "left_shoulder": (0.0, 0.0, -0.19),
    "right_hip": (0.0, -0.52, 0.10),
    "left_hip": (0.0, -0.52, -0.10),
}
SEGMENT_LENGTH_M: dict[str, float] = {
    "upper_arm": 0.30,
    "forearm": 0.27,
    "hand": 0.09,
    "thigh": 0.44,
    "shank": 0.42,
    "foot": 0.20,
}
# Direction from a segment's proximal to its distal end, in its own frame.
SEGMENT_AXIS: dict[str, tuple[float, float, float]] = {
    "foot": (1.0, 0.0, 0.0),
}
DOWN_Y = (0.0, -1.0, 0.0)
# Limb chains: attach point (BODY_POINTS key without side) and segments proximal to distal.
CHAINS: dict[str, tuple[str, tuple[str, ...]]] = {
    "arm": ("shoulder", ("upper_arm", "forearm", "hand")),
    "leg": ("hip", ("thigh", "shank", "foot")),
}
# Body frame -> display frame: facing -Y (the camera), Y up -> +Z, right -> -X.
M_DB = Rotation.from_matrix(np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]))
BED_SPACING_M = 1.2


def heading_from(q_ea: np.ndarray) -> float:
    """Patient heading ψ (rad, ENU, counter-clockwise from east) of the facing direction, from
    one segment orientation (4,) wxyz taken in the calibration pose. Uses the segment's
    mediolateral Z axis (X_B = up x Z_B), or X if Z is near vertical."""
    m = to_rotation(q_ea).as_matrix()
    z, x = m[:, 2], m[:, 0]
    if np.hypot(z[0], z[1]) > 0.5:
        return float(np.arctan2(z[0], -z[1]))
    return float(np.arctan2(x[1], x[0]))


def body_turn(heading_rad: float) -> Rotation:
    """R_EB: body frame (X facing, Y up, Z right) -> ENU for a patient facing `heading_rad`."""
    x = np.array([np.cos(heading_rad), np.sin(heading_rad), 0.0])
    y = np.array([0.0, 0.0, 1.0])
    return Rotation.from_matrix(np.column_stack([x, y, np.cross(x, y)]))


def display_rotation(heading_rad: float) -> Rotation:
    """D = M_DB * R_EB^-1: ENU -> display, so that the patient faces the camera."""
    return M_DB * body_turn(heading_rad).inv()


def bed_origin(index: int) -> np.ndarray:
    """Display position (3,) of bed number `index` (0, 1, ...): side by side along X."""
    return np.array([index * BED_SPACING_M, 0.0, 1.4])


@dataclass
class _History:
    t_ns: np.ndarray
    quat: np.ndarray  # (n, 4) wxyz


@dataclass(frozen=True)
class Pose:
    """Stick figure at `t_ns` (N,): `chains` name (`right_arm`) -> (N, K, 3) display points
    (attach point then each segment's distal end); `segment` the updated segment's frame:
    `origin` (N, 3) and `quat_xyzw` (N, 4) display orientation (rerun's layout)."""

    t_ns: np.ndarray
    chains: dict[str, np.ndarray]
    segment: str
    origin: np.ndarray
    quat_xyzw: np.ndarray


@dataclass
class BedPose:
    """Latest segment orientations of one bed and the stick figure they make.

    `origin` (3,) display position of the neck; `hold_s` how much history to keep for matching
    segments sampled at slightly different times (sample-and-hold)."""

    origin: np.ndarray
    hold_s: float = 2.0
    heading_rad: float | None = None
    history: dict[str, _History] = field(default_factory=dict)
    _display: tuple[float | None, Rotation] | None = field(default=None, repr=False)

    def display(self) -> Rotation:
        if self._display is None or self._display[0] != self.heading_rad:
            self._display = (self.heading_rad, display_rotation(self.heading_rad or 0.0))
        return self._display[1]

    def torso(self) -> np.ndarray:
        """(4, 2, 3) display strips of the static torso: head-neck, neck-pelvis, shoulders,
        hips (the body frame maps to the display by M_DB whatever the heading)."""
        p = {k: self.origin + M_DB.apply(np.array(v)) for k, v in BODY_POINTS.items()}
        return np.array(
            [
                [p["head"], p["neck"]],
                [p["neck"], p["pelvis"]],
                [p["left_shoulder"], p["right_shoulder"]],
                [p["left_hip"], p["right_hip"]],
            ]
        )

    def _at(self, segment: str, t_ns: np.ndarray) -> np.ndarray | None:
        """(N, 4) wxyz of `segment` held at times `t_ns`, or None if never seen."""
        h = self.history.get(segment)
        if h is None or len(h.t_ns) == 0:
            return None
        i = np.clip(np.searchsorted(h.t_ns, t_ns, side="right") - 1, 0, len(h.t_ns) - 1)
        return h.quat[i]

    def update(self, segment: str, t_ns: np.ndarray, quat: np.ndarray) -> Pose:
        """Add a batch of `segment` (`t_ns` (N,) int64, `quat` (N, 4) wxyz segment -> ENU) and
        return the stick figure at those times."""
        t_ns = np.asarray(t_ns, dtype=np.int64)
        quat = np.asarray(quat, dtype=np.float64)
        if self.heading_rad is None and len(quat):
            self.heading_rad = heading_from(quat[0])
        h = self.history.get(segment)
        if h is None:
            h = self.history[segment] = _History(t_ns.copy(), quat.copy())
        else:
            t_all = np.concatenate([h.t_ns, t_ns])
            q_all = np.concatenate([h.quat, quat])
            order = np.argsort(t_all, kind="stable")
            keep = t_all[order] >= t_all.max() - int(self.hold_s * 1e9)
            h.t_ns, h.quat = t_all[order][keep], q_all[order][keep]
        d = self.display()
        chains: dict[str, np.ndarray] = {}
        seg_origin = np.zeros((len(t_ns), 3))
        for side in SIDES:
            for name, (attach, segs) in CHAINS.items():
                start = self.origin + M_DB.apply(np.array(BODY_POINTS[f"{side}_{attach}"]))
                pts = [np.broadcast_to(start, (len(t_ns), 3))]
                for seg in segs:
                    q = self._at(f"{side}_{seg}", t_ns)
                    if q is None:
                        break
                    if f"{side}_{seg}" == segment:
                        seg_origin = pts[-1]
                    v = np.array(SEGMENT_AXIS.get(seg, DOWN_Y)) * SEGMENT_LENGTH_M[seg]
                    pts.append(pts[-1] + (d * to_rotation(q)).apply(v))
                if len(pts) > 1:
                    chains[f"{side}_{name}"] = np.stack(pts, axis=1)
        if segment in AXIAL_SEGMENTS:
            seg_origin = np.broadcast_to(self.origin, (len(t_ns), 3))
        q_disp = (d * to_rotation(quat)).as_quat() if len(quat) else np.zeros((0, 4))
        return Pose(
            t_ns=t_ns,
            chains=chains,
            segment=segment,
            origin=np.array(seg_origin),
            quat_xyzw=q_disp,
        )
