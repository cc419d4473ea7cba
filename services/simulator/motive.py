"""OptiTrack Motive 1.21-style CSV of the simulated segments (an optical reference).

Layout of shared/data/optitrack/sample_optitrack_take.csv: a metadata row, a blank row, the
header rows (asset type, name, ID, quantity, axis), then one row per frame. One rigid body per
segment per unit, `<unit>:upper_arm` and `<unit>:forearm`: rotation quaternion X, Y, Z, W,
position X, Y, Z (m), mean marker error. Motive world: Y up, the patient facing +Z (so right is
-X). Each rigid body was created in the calibration pose, so its local frame equals the world
frame at the first frame. Lines end in CRLF, as Motive writes them.
"""

from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

MOTIVE_RATE_HZ = 120.0
# Columns of R_MB: body X (facing) -> Motive +Z, body Y (up) -> +Y, body Z (right) -> -X.
R_MB = Rotation.from_matrix(np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]))
PATIENT_SPACING_M = 1.5


@dataclass
class MotiveSubject:
    """One unit's session as seen by the cameras.

    `unit` id; `session` its SimSession (needs `.model`); `motive_t0_s` Motive time at which the
    unit's session time t_s = 0 (`motive_time = t_s + motive_t0_s`); `origin_m` (3,) Motive
    position of the floor point under the patient.
    """

    unit: str
    session: object
    motive_t0_s: float
    origin_m: np.ndarray


def _rigid_bodies(
    subj: MotiveSubject, tau: np.ndarray, *, noise_deg: float, noise_m: float, rng
) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(name, quat xyzw (F, 4), position (F, 3)) of both segments at Motive times `tau` (F,)."""
    model = subj.session.model
    r_upper, r_fore = model.segment_rotations(tau - subj.motive_t0_s)
    p_upper, _, p_fore = model.positions(r_upper, r_fore)
    r_me = R_MB * model.r_eb.inv()
    out = []
    # The segments without their side: upper_arm and forearm for the elbow (the joint's pair).
    names = [g.removeprefix("right_").removeprefix("left_") for g in subj.session.segments]
    for seg, r_ea, p in zip(names, (r_upper, r_fore), (p_upper, p_fore), strict=True):
        r_ma = r_me * r_ea
        r_ml = r_ma * r_ma[0].inv()  # local frame = world frame at the first frame
        err = Rotation.from_rotvec(np.deg2rad(noise_deg) * rng.standard_normal((len(tau), 3)))
        quat = (err * r_ml).as_quat()
        pos = subj.origin_m + r_me.apply(p) + noise_m * rng.standard_normal((len(tau), 3))
        out.append((f"{subj.unit}:{seg}", quat, pos))
    return out


def write_motive_csv(
    path: str | Path,
    subjects: list[MotiveSubject],
    *,
    duration_s: float,
    start: _dt.datetime | None = None,
    noise_deg: float = 0.06,
    noise_m: float = 0.0002,
    rng: np.random.Generator | None = None,
) -> int:
    """Write the take; returns the number of frames.

    `duration_s` Motive take length (frames at 120 Hz from time 0); `start` wall clock of frame
    0 (metadata only); `noise_deg` rms per-axis optical orientation noise (≈0.1° total);
    `noise_m` rms position noise per axis.
    """
    rng = rng or np.random.default_rng()
    start = start or _dt.datetime.now()
    n = int(np.floor(duration_s * MOTIVE_RATE_HZ)) + 1
    tau = np.arange(n) / MOTIVE_RATE_HZ
    bodies = [
        b
        for s in subjects
        for b in _rigid_bodies(s, tau, noise_deg=noise_deg, noise_m=noise_m, rng=rng)
    ]
    stamp = start.strftime("%Y-%m-%d %I.%M.%S")
    meta = [
        "Format Version", "1.21",
        "Take Name", f"Take {stamp} {start.strftime('%p')}",
        "Capture Frame Rate", f"{MOTIVE_RATE_HZ:.6f}",
        "Export Frame Rate", f"{MOTIVE_RATE_HZ:.6f}",
        "Capture Start Time", f"{stamp}.{start.microsecond // 1000:03d} {start.strftime('%p')}",
        "Total Frames in Take", str(n),
        "Total Exported Frames", str(n),
        "Rotation Type", "Quaternion",
        "Length Units", "Meters",
        "Coordinate Space", "Global",
    ]  # fmt: skip
    types, names, ids, quantity, axis = ["", ""], ["", ""], ["", ""], ["", ""], ["Frame", "Time"]
    cols = [tau[:, None]]
    for name, quat, pos in bodies:
        asset_id = "".join(f"{b:02X}" for b in rng.integers(0, 256, 16))
        types += ["Rigid Body"] * 8
        names += [name] * 8
        ids += [f'"{asset_id}"'] * 8
        quantity += ["Rotation"] * 4 + ["Position"] * 3 + ["Error Per Marker"]
        axis += ["X", "Y", "Z", "W", "X", "Y", "Z", ""]
        marker_err = np.abs(rng.normal(0.0003, 0.0001, (n, 1)))
        cols += [quat, pos, marker_err]
    data = np.concatenate(cols, axis=1)
    with open(path, "w", encoding="ascii", newline="") as f:
        f.write(",".join(meta) + "\r\n\r\n")
        for row in (types, names, ids, quantity, axis):
            f.write(",".join(row) + "\r\n")
        fmt = "%d," + ",".join(["%.6f"] * data.shape[1]) + "\r\n"
        for i, row in enumerate(data.tolist()):
            f.write(fmt % (i, *row))
    return n
