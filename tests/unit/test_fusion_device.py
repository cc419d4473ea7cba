"""Kinds Q and E: the unit's own orientation as the same arrays as VQF's (round trips)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from schemas.batches import DEVICE_EULER, DEVICE_QUAT, FLAG_DEVICE, FLAG_RESYNC
from schemas.quat import from_rotation, to_rotation
from services.fusion.device import GRAVITY, euler_to_quat, normalize_quat, pseudo_imu
from services.fusion.filters import FilterBank


def quat_to_euler(quat: np.ndarray) -> np.ndarray:
    """(N, 4) `w, x, y, z` -> (N, 3) yaw, pitch, roll (rad, intrinsic z-y'-x''): the inverse of
    `euler_to_quat` for pitch within (-90°, 90°), to check it by round trips."""
    return to_rotation(np.asarray(quat).reshape(-1, 4)).as_euler("ZYX")


def test_euler_is_intrinsic_zyx_in_enu() -> None:
    # Yaw 90°: the sensor's x axis points north (ENU y); then pitch 30° tips the nose down
    # (right-handed about the new y), roll about the final x.
    q = euler_to_quat(np.radians([[90.0, 0.0, 0.0]]))
    assert np.allclose(to_rotation(q).apply([1.0, 0.0, 0.0]), [[0.0, 1.0, 0.0]], atol=1e-12)
    q = euler_to_quat(np.radians([[0.0, 30.0, 0.0]]))
    nose = to_rotation(q).apply([1.0, 0.0, 0.0])[0]
    assert nose == pytest.approx([np.cos(np.radians(30)), 0.0, -np.sin(np.radians(30))])
    expect = (
        Rotation.from_euler("z", 40, degrees=True)
        * Rotation.from_euler("y", -20, degrees=True)
        * Rotation.from_euler("x", 10, degrees=True)
    )
    q = euler_to_quat(np.radians([[40.0, -20.0, 10.0]]))
    assert np.allclose(q[0], from_rotation(expect))


def test_quat_euler_round_trips() -> None:
    rng = np.random.default_rng(4)
    e = np.column_stack(
        [
            rng.uniform(-np.pi, np.pi, 200),
            rng.uniform(-1.5, 1.5, 200),
            rng.uniform(-np.pi, np.pi, 200),
        ]
    )
    q = euler_to_quat(e)
    assert np.allclose(np.cos(quat_to_euler(q) - e), 1.0)  # equal modulo 2π
    back = euler_to_quat(quat_to_euler(q))
    assert np.allclose(back, q)


def test_normalize_quat_fixes_norm_and_sign() -> None:
    q = normalize_quat(np.array([[-2.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0], [1, 1, 1, 1.0]]))
    assert np.allclose(q, [[1, 0, 0, 0], [1, 0, 0, 0], [0.5, 0.5, 0.5, 0.5]])


def test_q_and_e_batches_give_the_same_orientation() -> None:
    rng = np.random.default_rng(5)
    r = Rotation.random(30, random_state=6)
    t_us = 1_000_000 + np.arange(30) * 16_667
    q = DEVICE_QUAT.empty(30)
    q["t_us"], q["seq"], q["t_host_ns"] = t_us, np.arange(30), 0
    q["quat"] = from_rotation(r) * rng.choice([-1.0, 1.0], (30, 1)) * 1.0005  # sign, norm
    e = DEVICE_EULER.empty(30)
    e["t_us"], e["seq"], e["t_host_ns"] = t_us, np.arange(30), 0
    e["euler"] = r.as_euler("ZYX")
    bank = FilterBank(reorder_window_s=0)
    oq = bank.push("u", 0, DEVICE_QUAT, q)[0]
    oe = bank.push("u", 1, DEVICE_EULER, e)[0]
    assert np.allclose(oq.quat, oe.quat, atol=1e-9)
    assert np.allclose(oq.quat, from_rotation(r), atol=1e-9)
    assert np.all(oq.flags & FLAG_DEVICE) and oq.flags[0] & FLAG_RESYNC
    assert not np.any(oq.bias)


def test_pseudo_imu_of_a_turning_sensor() -> None:
    rate = 0.5  # rad/s about the sensor's z
    t_us = np.arange(20) * 10_000
    r = Rotation.from_euler("x", 20, degrees=True) * Rotation.from_rotvec(
        np.outer(rate * t_us * 1e-6, [0, 0, 1.0])
    )
    acc, gyr, mag = pseudo_imu(from_rotation(r), t_us)
    assert np.allclose(gyr[1:], [0.0, 0.0, rate], atol=1e-9)
    assert np.allclose(np.linalg.norm(acc, axis=1), GRAVITY)
    assert np.allclose(r.apply(acc), [0.0, 0.0, GRAVITY])
    assert np.allclose(r.apply(mag), [0.0, 1.0, 0.0])
