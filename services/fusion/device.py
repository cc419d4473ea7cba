"""Kinds Q and E: the unit's on-board orientation, converted to the same arrays as VQF's output
(`DeviceConverter`, the device counterpart of `imu_filter.ImuFilter`).

Both describe the rotation sensor -> ENU. Q is `w, x, y, z`; E is yaw, pitch, roll in radians
(ingest converts the wire's degrees), intrinsic z-y'-x'': `R = Rz(yaw) Ry'(pitch) Rx''(roll)`,
scipy `"ZYX"` (upper case = intrinsic).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from schemas.batches import DEVICE_QUAT, FLAG_DEVICE, FLAG_RESYNC, BatchKind
from schemas.quat import from_rotation, to_rotation
from services.fusion.imu_filter import Orientations

GRAVITY = 9.80665  # m/s², for the pseudo accelerometer of device data


def normalize_quat(quat: np.ndarray) -> np.ndarray:
    """(N, 4) `w, x, y, z` -> unit quaternions with w >= 0 (zero rows become identity)."""
    q = np.array(quat, dtype=np.float64, ndmin=2)
    n = np.linalg.norm(q, axis=1, keepdims=True)
    bad = n[:, 0] < 1e-9
    q[bad] = (1.0, 0.0, 0.0, 0.0)
    n[bad] = 1.0
    q /= n
    return np.where(q[:, :1] < 0, -q, q)


def euler_to_quat(euler: np.ndarray) -> np.ndarray:
    """(N, 3) yaw, pitch, roll (rad, intrinsic z-y'-x'', ENU) -> (N, 4) `w, x, y, z`."""
    e = np.asarray(euler, dtype=np.float64).reshape(-1, 3)
    return from_rotation(Rotation.from_euler("ZYX", e))


def pseudo_imu(
    quat: np.ndarray, t_us: np.ndarray, *, prev_quat: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Accelerometer, gyroscope and magnetometer readings a still-or-moving sensor with these
    orientations would give, for the stillness check and eq. 4-9 on device data (no raw data).

    quat: (N, 4) sensor -> ENU; t_us: (N,) µs; prev_quat: (4,) the sample before the batch.
    Returns acc (N, 3) m/s² (gravity only), gyr (N, 3) rad/s (from successive orientations,
    sensor frame; the first row is 0 without prev_quat), mag (N, 3) the unit vector to
    magnetic north (horizontal, ENU y), all in the sensor frame.
    """
    r = to_rotation(quat)
    inv = r.inv()
    acc = inv.apply(np.array([0.0, 0.0, GRAVITY]))
    mag = inv.apply(np.array([0.0, 1.0, 0.0]))
    n = len(quat)
    gyr = np.zeros((n, 3))
    if n:
        q_prev = np.empty_like(np.asarray(quat, dtype=np.float64))
        q_prev[1:] = quat[:-1]
        q_prev[0] = quat[0] if prev_quat is None else prev_quat
        t = np.asarray(t_us, dtype=np.float64)
        dt = np.empty(n)
        dt[1:] = np.diff(t) * 1e-6
        dt[0] = dt[1] if n > 1 else 1.0
        if prev_quat is None:
            dt[0] = max(dt[0], 1e-6)
        # Body-frame rate: R_prev^-1 R_k = exp(ω dt).
        rel = to_rotation(q_prev).inv() * r
        gyr = rel.as_rotvec() / np.maximum(dt, 1e-6)[:, None]
    return acc.reshape(n, 3), gyr, mag.reshape(n, 3)


class DeviceConverter:
    """Kinds Q/E of one sensor: the unit's orientation as `Orientations` (FLAG_DEVICE)."""

    def __init__(self, kind: BatchKind) -> None:
        self.kind = kind
        self.resets = 0
        self._prev: np.ndarray | None = None
        self._flag_next = FLAG_RESYNC

    def reset(self) -> None:
        self._prev = None
        self._flag_next = FLAG_RESYNC
        self.resets += 1

    def feed(self, samples: np.ndarray) -> Orientations | None:
        if len(samples) == 0:
            return None
        if self.kind is DEVICE_QUAT:
            q = normalize_quat(samples["quat"])
        else:
            q = euler_to_quat(samples["euler"])
        t = samples["t_us"].astype(np.int64)
        acc, gyr, mag = pseudo_imu(q, t, prev_quat=self._prev)
        flags = np.full(len(q), FLAG_DEVICE, dtype=np.uint8)
        resync_at = 0 if self._flag_next else -1
        flags[0] |= self._flag_next
        self._flag_next = 0
        self._prev = q[-1]
        return Orientations(t, q, np.zeros((len(q), 3)), flags, acc, gyr, mag, resync_at)
