"""OpenSim exports (pure core): joint angles as `.mot`, segment orientations as OpenSense `.sto`.

`.mot` (OpenSim Storage, version 1): a header `name / version=1 / nRows / nColumns /
inDegrees=yes / endheader`, then a tab-separated table whose first column is `time` (s). The
columns keep kinestream's names (`right_elbow_flexion_deg`, ...), with kinestream's signs;
they drive a model only after renaming to its coordinates.

`.sto` (OpenSense orientations, version 3): `DataRate / DataType=Quaternion / version=3 /
OpenSimVersion / endheader`, then `time` and one column per IMU named `<body>_imu`, each cell
`w,x,y,z`. Segments map to OpenSim body names (Rajagopal/MoBL: thorax -> torso, upper arm ->
humerus, forearm -> radius, ...), so the IMU Placer finds the bodies. The quaternions are the
calibrated segment orientations (segment -> ENU); ENU is Z-up, so set the IMU Placer's
`sensor_to_opensim_rotations` to `-1.5708 0 0` (as for Xsens data).
"""

from __future__ import annotations

from typing import TextIO

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from schemas.quat import from_rotation, to_rotation

OPENSIM_BODY: dict[str, str] = {
    "head": "head",
    "thorax": "torso",
    "pelvis": "pelvis",
    "upper_arm": "humerus",
    "forearm": "radius",
    "hand": "hand",
    "thigh": "femur",
    "shank": "tibia",
    "foot": "calcn",
}


def imu_column(segment: str) -> str:
    """`right_forearm` -> `radius_r_imu`, `thorax` -> `torso_imu`."""
    for side, tag in (("right", "r"), ("left", "l")):
        if segment.startswith(side + "_"):
            return f"{OPENSIM_BODY[segment[len(side) + 1 :]]}_{tag}_imu"
    return f"{OPENSIM_BODY[segment]}_imu"


def write_mot(out: TextIO, *, name: str, t_s: np.ndarray, columns: dict[str, np.ndarray]) -> int:
    """OpenSim motion file. t_s: (N,) seconds; columns: name -> (N,) degrees (NaN kept)."""
    names = list(columns)
    n = len(t_s)
    out.write(
        f"{name}\nversion=1\nnRows={n}\nnColumns={1 + len(names)}\ninDegrees=yes\nendheader\n"
    )
    out.write("\t".join(["time", *names]) + "\n")
    table = np.column_stack([np.asarray(t_s, dtype=np.float64)] + [columns[c] for c in names])
    for row in table.tolist():
        out.write("\t".join("NaN" if v != v else f"{v:.8f}" for v in row) + "\n")
    return n


def common_grid(
    streams: dict[str, tuple[np.ndarray, np.ndarray]],
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Resample segment orientations onto one time axis by SLERP.

    streams: segment -> (t_ns (N,), quat w x y z (N, 4)). The axis is the times of the segment
    with the most samples, limited to where every segment has data (OpenSense wants full rows).
    Returns (t_ns (M,), segment -> quat (M, 4))."""
    clean: dict[str, tuple[np.ndarray, Rotation]] = {}
    for seg, (t, q) in streams.items():
        t = np.asarray(t, dtype=np.int64)
        order = np.argsort(t, kind="stable")
        t, q = t[order], np.asarray(q)[order]
        keep = np.concatenate(([True], np.diff(t) > 0))  # Slerp needs strictly increasing times
        if keep.sum() >= 2:
            clean[seg] = (t[keep], to_rotation(q[keep]))
    if not clean:
        return np.zeros(0, np.int64), {}
    ref = max(clean, key=lambda s: len(clean[s][0]))
    lo = max(t[0] for t, _ in clean.values())
    hi = min(t[-1] for t, _ in clean.values())
    grid = clean[ref][0]
    grid = grid[(grid >= lo) & (grid <= hi)]
    out = {}
    for seg, (t, rot) in clean.items():
        x = (t - t[0]) * 1e-9  # seconds from the stream start: float64 keeps ns-level precision
        out[seg] = from_rotation(Slerp(x, rot)((grid - t[0]) * 1e-9))
    return grid, out


def write_sto(
    out: TextIO, *, t_s: np.ndarray, quats: dict[str, np.ndarray], data_rate_hz: float
) -> int:
    """OpenSense orientation file. t_s: (N,) s; quats: segment -> (N, 4) w x y z."""
    segs = list(quats)
    out.write(
        f"DataRate={data_rate_hz:.6f}\nDataType=Quaternion\nversion=3\n"
        "OpenSimVersion=4.1\nendheader\n"
    )
    out.write("\t".join(["time", *(imu_column(s) for s in segs)]) + "\n")
    cols = [quats[s].tolist() for s in segs]
    for i, t in enumerate(np.asarray(t_s, dtype=np.float64).tolist()):
        cells = [f"{t:.6f}"] + [",".join(f"{v:.8f}" for v in c[i]) for c in cols]
        out.write("\t".join(cells) + "\n")
    return len(t_s)
