"""What the fusion engine tests share: a simulated unit's messages as ingest publishes them, a
bed of one unit's arm, and feeding messages pass by pass into a `FusionEngine`.

A message is `(arrival host ns, unit, sensor, kind, batch)`; lists of them are in arrival
order. Passes are `PASS_NS` long from `HOST0`, as `kinestream fusion` runs them.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import numpy as np

from schemas.batches import IMU, BatchKind
from schemas.messages import Calibration, SensorCalibration
from services.fusion.assignment import mount_quat
from services.fusion.engine import FusionEngine
from services.fusion.outputs import Out
from services.simulator.core import SimSession
from tests.bundles_support import bundle

HOST0 = 1_700_000_000_000_000_000
PASS_NS = 20_000_000
SITE = "t"

Message = tuple[int, str, int, BatchKind, np.ndarray]
Part = tuple[BatchKind, str, int, np.ndarray]  # a bundle stream: tests.bundles_support.bundle


def frames(sim: SimSession, rng: np.random.Generator, *, impair: bool) -> list[int]:
    """Frame indices in send order: neighbours swapped, holes, a duplicate, a late frame."""
    order = list(range(sim.n))
    if impair:
        for i in rng.choice(np.arange(20, sim.n - 2), size=sim.n // 30, replace=False):
            order[i], order[i + 1] = order[i + 1], order[i]
        lost = set(range(300, 303)) | set(range(600, 641))  # filled; a resync (0.68 s)
        order = [k for k in order if k not in lost]
        at = order.index(800)
        order.insert(at + 1, 800)  # a duplicate
        late = order.index(900)
        order.insert(late + 10, order.pop(late))  # 10 frames late: older than the window
    return order


def messages(
    sim: SimSession, unit: str, *, kind: BatchKind, rng, impair=False, reboot_at=None, pause=None
) -> list[Message]:
    """[(arrival ns, unit, sensor, kind, batch)] like ingest publishes them."""
    t_us = sim.t_us.copy()
    seq = np.arange(sim.n, dtype=np.int64)
    if reboot_at is not None:  # the unit restarts: clock near zero, seq from 0
        t_us[reboot_at:] = t_us[reboot_at:] - t_us[reboot_at] + 250_000
        seq[reboot_at:] -= reboot_at
    host = HOST0 + (sim.t_s * 1e9).astype(np.int64) + 400_000
    host += rng.exponential(2e6, sim.n).astype(np.int64)
    order = frames(sim, rng, impair=impair)
    out = []
    k = 0
    while k < len(order):
        idx = np.array(order[k : k + int(rng.integers(1, 9))])
        k += len(idx)
        arrival = int(host[idx].max())
        for s in (0, 1):
            if pause is not None and s == pause[0] and pause[1] <= idx[0] < pause[2]:
                continue
            x = kind.empty(len(idx))
            x["t_us"], x["t_host_ns"], x["seq"] = t_us[idx], arrival, seq[idx] % (1 << 32)
            if kind is IMU:
                x["acc"], x["gyr"], x["mag"] = sim.acc[s, idx], sim.gyr[s, idx], sim.mag[s, idx]
            else:
                x["quat"] = sim.sensor_quat[s, idx]
            out.append((arrival, unit, s, kind, x))
    return out


def bed(i: int, unit: str, arm: str = "right") -> dict:
    """Clinic-file bed `bed-<i>`: `unit`'s sensor 0 on the upper arm, 1 on the forearm."""
    return {
        "id": f"bed-{i}",
        "patient": f"p-{i}",
        "sensors": [
            {"unit": unit, "sensor": 0, "segment": f"{arm}_upper_arm", "mount_deg": [0, 0, 90]},
            {"unit": unit, "sensor": 1, "segment": f"{arm}_forearm", "mount_deg": [180, 0, 90]},
        ],
    }


def bundle_streams(msgs: list[Message]) -> list[Part]:
    """The messages as the streams of one bundle."""
    return [(kind, unit, s, x) for _, unit, s, kind, x in msgs]


def passes(msgs: list[Message], *, after: int = 2) -> Iterator[tuple[int, list[Message]]]:
    """(end host ns, the messages that arrived before it) of every pass from HOST0 on, empty
    ones too (the timers run in them), until `after` passes past the last arrival."""
    k = 0
    for p in range((msgs[-1][0] - HOST0) // PASS_NS + after):
        end = HOST0 + (p + 1) * PASS_NS
        j = k
        while j < len(msgs) and msgs[j][0] < end:
            j += 1
        yield end, msgs[k:j]
        k = j


def feed(
    eng: FusionEngine,
    msgs: list[Message],
    *,
    extra: Callable[[int, int], list[Part]] | None = None,
) -> Iterator[list[Out]]:
    """`msgs` into `eng` pass by pass: what arrived during a pass goes in one bundle (every
    sensor's batches, as one ingest drain sends them) handled at the pass's end, then the
    pass's tick; yields what each pass drained (`drain_batches()`). `extra(pass index, end)`
    adds streams to a pass's bundle."""
    for p, (end, arrived) in enumerate(passes(msgs)):
        streams = bundle_streams(arrived) + (extra(p, end) if extra is not None else [])
        if streams:
            eng.handle_bundle(bundle(streams), now_ns=end - 1)
        eng.tick(end)
        yield eng.drain_batches()


ARM_MOUNTS = (("right_upper_arm", (0, 0, 90)), ("right_forearm", (180, 0, 90)))


def arm_calibration(*, site: str, bed: str, unit: str, mounts: tuple = ARM_MOUNTS) -> Calibration:
    """An accepted calibration of one unit's sensors 0, 1 on (segment, nominal mount_deg)
    `mounts` (identity corrections, a level still pose): what a restored state holds."""
    eye = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    sensors = [
        SensorCalibration(
            unit=unit,
            sensor=i,
            segment=seg,
            mount_nominal=tuple(mount_quat(m)),
            sensor_to_segment=(1.0, 0.0, 0.0, 0.0),
            correction_deg=3.0,
            acc_mean=(0.0, 9.8, 0.0),
            mag_mean=(0.0, 20.0, -40.0),
            basis=eye,
            m_matrix=eye,
            gyr_norm_max=0.01,
            acc_std_max=0.01,
        )
        for i, (seg, m) in enumerate(mounts)
    ]
    return Calibration(site=site, bed=bed, t_ns=5, ok=True, sensors=sensors)
