"""MPU-9250-like sensor synthesis: specific force, angular rate and magnetic field.

Sensor orientation `R_ES = R_EA * R_AS` (the true mount, misalignment included). Derivatives
are central differences with a 1 ms step on the analytic (C2) trajectory, which is as accurate
as a 1 kHz internal grid and costs a few vectorised trajectory evaluations.

The gyroscope reports the mean angular rate over the sample interval that ends at the sample
time, as the MPU-9250's digital low-pass filter does (group delay of half a sample). A
strapdown filter that integrates sample k over (t_{k-1}, t_k] is then exact; an instantaneous
rate would make every filter lead the truth by half a sample (8 ms at 60 Hz).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from services.simulator.body import ArmModel

G = 9.80665  # m/s², standard gravity
# Earth field in ENU, µT: 25 µT horizontal towards north, 40 µT down (|B| = 47 µT, dip 58°).
EARTH_FIELD_UT = np.array([0.0, 25.0, -40.0])
# White-noise rms per axis at noise = 1 (MPU-9250 datasheet order of magnitude).
GYRO_NOISE_RAD_S = 0.01
ACC_NOISE_M_S2 = 0.02
MAG_NOISE_UT = 0.3
DIFF_STEP_S = 1e-3


@dataclass
class ImuSignals:
    """Truth and measured signals of the two sensors (0 upper arm, 1 forearm).

    `sensor_rot` list of 2 Rotations (N,) sensor -> ENU; `acc` (2, N, 3) m/s², `gyr` (2, N, 3)
    rad/s, `mag` (2, N, 3) µT, all in sensor frames; `positions` (2, N, 3) m ENU.
    """

    sensor_rot: list[Rotation]
    acc: np.ndarray
    gyr: np.ndarray
    mag: np.ndarray
    positions: np.ndarray


def synthesize(
    *,
    model: ArmModel,
    mounts: list[Rotation],
    t_s: np.ndarray,
    gyro_bias: np.ndarray,
    disturbance_ut: np.ndarray,
    noise: float,
    rng: np.random.Generator,
) -> ImuSignals:
    """Sensor signals at true times `t_s` (N,) s.

    `mounts` two R_AS (single rotations); `gyro_bias` (2, 3) rad/s added to the gyroscope;
    `disturbance_ut` (N, 3) µT ENU local field added to the Earth field; `noise` scales the
    white noise (0 = noiseless).
    """
    t_s = np.asarray(t_s, dtype=np.float64)
    n = len(t_s)
    h = DIFF_STEP_S
    dt = float(np.median(np.diff(t_s))) if n > 1 else h  # sample period, s
    # One vectorised evaluation at t - h, t, t + h, and t - dt for the gyroscope.
    r_upper, r_fore = model.segment_rotations(np.concatenate([t_s - h, t_s, t_s + h, t_s - dt]))
    p_upper, _, p_fore = model.positions(r_upper[: 3 * n], r_fore[: 3 * n])

    rots, acc, gyr, mag, pos = [], [], [], [], []
    for i, (r_seg, p) in enumerate(((r_upper, p_upper), (r_fore, p_fore))):
        r_es = r_seg * mounts[i]
        r_now, r_before = r_es[n : 2 * n], r_es[3 * n :]
        # Body-frame mean angular rate over (t - dt, t]: rotvec(R(t-dt)⁻¹ R(t)) / dt.
        omega = (r_before.inv() * r_now).as_rotvec() / dt
        a_lin = (p[2 * n :] - 2 * p[n : 2 * n] + p[:n]) / (h * h)
        # Specific force: what an accelerometer at rest reads is +1 g upwards.
        f_e = a_lin + np.array([0.0, 0.0, G])
        m_e = EARTH_FIELD_UT + disturbance_ut
        rots.append(r_now)
        acc.append(r_now.inv().apply(f_e) + noise * ACC_NOISE_M_S2 * rng.standard_normal((n, 3)))
        gyr.append(omega + gyro_bias[i] + noise * GYRO_NOISE_RAD_S * rng.standard_normal((n, 3)))
        mag.append(r_now.inv().apply(m_e) + noise * MAG_NOISE_UT * rng.standard_normal((n, 3)))
        pos.append(p[n : 2 * n])
    return ImuSignals(
        sensor_rot=rots,
        acc=np.stack(acc),
        gyr=np.stack(gyr),
        mag=np.stack(mag),
        positions=np.stack(pos),
    )
