"""IMC1 record text (shared/protocol/imocap-udp-v1.md) for a simulated unit's session.

One datagram per unit frame holding both sensors' records, plus a status datagram (kind S, on
sensor 0) every `status_every_s` seconds. `seq` counts every record of a (unit, sensor),
status records included, and wraps at 2^32; `t_us` is the unit's own clock.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from schemas.quat import from_rotation, to_rotation
from services.simulator.imu import G

SEQ_MOD = 2**32
KINDS = ("R", "Q", "E")
MAX_DATAGRAM = 1472


@dataclass
class WireStream:
    """A unit's datagrams in generation order.

    `lines[d]` the record lines of datagram d; `sensors` (D, 2) int records per sensor in each
    datagram; `t_s` (D,) true generation time, s since session start; `is_status` (D,) bool.
    """

    lines: list[tuple[str, ...]]
    sensors: np.ndarray
    t_s: np.ndarray
    is_status: np.ndarray

    def payload(self, d: int) -> bytes:
        return "\n".join(self.lines[d]).encode("ascii")


def _rows(values: np.ndarray) -> list[str]:
    """(N, k) floats -> N comma-joined strings with 6 significant digits."""
    fmt = ",".join(["%.6g"] * values.shape[1])
    return [fmt % tuple(r) for r in values.tolist()]


def _noisy(quat: np.ndarray, *, sigma_deg: float, rng: np.random.Generator) -> Rotation:
    """Sensor->ENU orientation (N, 4) wxyz with a small on-board-filter error (rms per axis)."""
    r = to_rotation(quat)
    if sigma_deg <= 0:
        return r
    err = Rotation.from_rotvec(np.deg2rad(sigma_deg) * rng.standard_normal((len(quat), 3)))
    return err * r


def sensor_values(
    session, *, sensor: int, kind: str, q_noise_deg: float, rng: np.random.Generator
) -> list[str]:
    """Value fields (after `kind`) of every frame of one sensor: R in g, deg/s, µT; Q wxyz;
    E yaw, pitch, roll degrees (intrinsic z-y'-x'', ENU)."""
    if kind == "R":
        vals = np.concatenate(
            [session.acc[sensor] / G, np.rad2deg(session.gyr[sensor]), session.mag[sensor]],
            axis=1,
        )
    elif kind == "Q":
        vals = from_rotation(_noisy(session.sensor_quat[sensor], sigma_deg=q_noise_deg, rng=rng))
    elif kind == "E":
        r = _noisy(session.sensor_quat[sensor], sigma_deg=q_noise_deg, rng=rng)
        vals = r.as_euler("ZYX", degrees=True)
    else:
        raise ValueError(f"kind must be one of {KINDS}, not {kind!r}")
    return _rows(vals)


def format_status(*, battery: int, rate_hz: float, mode: str = "STA") -> str:
    rate = int(rate_hz) if float(rate_hz).is_integer() else rate_hz
    return f"battery={battery},rate={rate},mode={mode}"


def format_frames(
    session,
    *,
    unit: str,
    kind: str = "R",
    seq_start: tuple[int, int] = (0, 0),
    status_every_s: float = 1.0,
    battery: int = 87,
    q_noise_deg: float = 0.2,
    rng: np.random.Generator | None = None,
) -> WireStream:
    """All datagrams of a `SimSession` as IMC1 text.

    `seq_start` first seq of sensor 0 and 1; `status_every_s` period of the S record (<= 0:
    none), sent after the frame it follows; `battery` initial percentage (falls 1 per 5 min);
    `q_noise_deg` rms per-axis error of the Q/E on-board orientation.
    """
    rng = rng or np.random.default_rng()
    n = session.n
    values = [
        sensor_values(session, sensor=s, kind=kind, q_noise_deg=q_noise_deg, rng=rng)
        for s in (0, 1)
    ]
    every = round(status_every_s * session.rate_hz) if status_every_s > 0 else 0
    status_after = np.zeros(n, dtype=bool)
    if every > 0:
        status_after[::every] = True
    # Sensor 0's seq advances over its data and status records interleaved in send order.
    incr0 = 1 + status_after.astype(np.int64)
    seq0_data = (seq_start[0] + np.concatenate([[0], np.cumsum(incr0)[:-1]])) % SEQ_MOD
    seq1 = (seq_start[1] + np.arange(n, dtype=np.int64)) % SEQ_MOD

    lines: list[tuple[str, ...]] = []
    sensors: list[tuple[int, int]] = []
    t_gen: list[float] = []
    is_status: list[bool] = []
    t_us = session.t_us.tolist()
    s0, s1 = seq0_data.tolist(), seq1.tolist()
    for k in range(n):
        lines.append(
            (
                f"IMC1,{unit},0,{s0[k]},{t_us[k]},{kind},{values[0][k]}",
                f"IMC1,{unit},1,{s1[k]},{t_us[k]},{kind},{values[1][k]}",
            )
        )
        sensors.append((1, 1))
        t_gen.append(session.t_s[k])
        is_status.append(False)
        if status_after[k]:
            pct = max(5, battery - int(session.t_s[k] // 300))
            status = format_status(battery=pct, rate_hz=session.rate_hz)
            lines.append((f"IMC1,{unit},0,{(s0[k] + 1) % SEQ_MOD},{t_us[k]},S,{status}",))
            sensors.append((1, 0))
            t_gen.append(session.t_s[k])
            is_status.append(True)
    return WireStream(
        lines=lines,
        sensors=np.asarray(sensors, dtype=np.int64).reshape(-1, 2),
        t_s=np.asarray(t_gen),
        is_status=np.asarray(is_status, dtype=bool),
    )
