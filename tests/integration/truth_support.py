"""A recording of a simulated right arm against the simulator's truth file (`kinestream
simulate --truth`): the tests that record a real session through `kinestream run` and judge
its angles, live or reprocessed."""

from __future__ import annotations

import numpy as np

from recording.reader import open_recording
from tests.integration.pipeline_support import true_seconds

UNIT = "imocap-sim00"
COLS = ("right_elbow_flexion_deg", "right_forearm_pronation_deg")


def truth_rmse(path, z, *, from_true_s: float) -> tuple[float, float]:
    """RMSE (deg) of flexion and pronation against the truth, over the joint samples after
    `from_true_s` (true session seconds): each recorded sample's session time goes back to the
    unit clock through the file's own orientation batches (t_ns -> t_us), then to true time."""
    rec = open_recording(path)
    t_ns, angles = rec.joint_angles()
    ts = true_seconds(rec, t_ns, z, unit=UNIT)
    keep = ts > from_true_s
    out = []
    for col in COLS:
        err = angles[col][keep] - np.interp(ts[keep], z[f"{UNIT}/t_s"], z[f"{UNIT}/{col}"])
        out.append(float(np.sqrt(np.nanmean(err**2))))
    return out[0], out[1]


def live_calibrated_from_s(path, z) -> float:
    """True session time (s) from which the live recording's angles are calibrated."""
    rec = open_recording(path)
    cal = min(c.t_ns for c in rec.calibrations() if c.ok and c.method == "static")
    return float(true_seconds(rec, cal, z, unit=UNIT))
