"""Fusion throughput: samples/s through the service's pipeline for 1, 100 and 1,000 sensors.

    python benchmarks/fusion_throughput.py [--seconds 10] [--batch 6] [--sensors 1,100,1000]

Per sensor, synthetic kind-R data at 60 Hz (a slow tumble) is cut into batches of `--batch`
samples (6 = one ingest batch per 100 ms) and encoded as `schemas.batches.IMU` payloads. The
"service" row runs what `kinestream fusion` does per message minus the Zenoh hop: decode,
assignment lookup, session clock, reorder buffer, VQF, segment orientation, calibration ring,
encode of the ORIENTATION and SEGMENT outputs, one processing pass (`FusionEngine.tick`) per
round of batches. The baseline row is bare
`vqf.VQF(1/60).updateBatch(gyr, acc, mag)` on the same batches (the filter alone). The target
is >= 200k samples/s in one process.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import vqf

from schemas import batches
from schemas.batches import IMU
from schemas.config import parse_clinic_config
from services.fusion.engine import FusionEngine, OrientationOut, SegmentOut
from services.fusion.settings import FusionSettings

RATE_HZ = 60.0


def make_stream(n: int, seed: int) -> np.ndarray:
    """(n,) IMU samples: a sensor tumbling slowly, gravity and a 47 µT field, small noise."""
    rng = np.random.default_rng(seed)
    x = IMU.empty(n)
    t = np.arange(n) / RATE_HZ
    x["t_us"] = 10_000_000 + (t * 1e6).astype(np.int64)
    x["t_host_ns"] = 1_700_000_000_000_000_000 + (t * 1e9).astype(np.int64) + 500_000
    x["seq"] = np.arange(n)
    x["gyr"] = 0.3 * np.sin(t[:, None] * [0.7, 1.1, 1.3]) + 0.01 * rng.standard_normal((n, 3))
    x["acc"] = [0.0, 0.0, 9.81] + 0.02 * rng.standard_normal((n, 3))
    x["mag"] = [0.0, 25.0, -40.0] + 0.3 * rng.standard_normal((n, 3))
    return x


def config(units: int) -> dict:
    beds = []
    for u in range(units):
        beds.append(
            {
                "id": f"bed-{u}",
                "patient": f"p-{u:04d}",
                "sensors": [
                    {
                        "unit": f"u{u}",
                        "sensor": 0,
                        "segment": "right_upper_arm",
                        "mount_deg": [0, 0, 90],
                    },
                    {
                        "unit": f"u{u}",
                        "sensor": 1,
                        "segment": "right_forearm",
                        "mount_deg": [180, 0, 90],
                    },
                ],
            }
        )
    return {"site": "bench", "auto_calibrate": False, "beds": beds}


def messages(sensors: int, n: int, batch: int) -> list[tuple[str, int, bytes]]:
    """Payloads in arrival order: every sensor's k-th batch, then the (k+1)-th, ..."""
    streams = [make_stream(n, s) for s in range(sensors)]
    out = []
    for k in range(0, n, batch):
        for s in range(sensors):
            out.append((f"u{s // 2}", s % 2, batches.encode(IMU, streams[s][k : k + batch])))
    return out


def run_baseline(msgs: list[tuple[str, int, bytes]], sensors: int) -> float:
    filters = {(f"u{s // 2}", s % 2): vqf.VQF(1 / RATE_HZ) for s in range(sensors)}
    arrays = [(u, s, batches.decode(p, IMU)[1]) for u, s, p in msgs]
    t0 = time.perf_counter()
    for u, s, x in arrays:
        filters[(u, s)].updateBatch(
            np.ascontiguousarray(x["gyr"]),
            np.ascontiguousarray(x["acc"]),
            np.ascontiguousarray(x["mag"]),
        )
    return time.perf_counter() - t0


def run_service(msgs: list[tuple[str, int, bytes]], sensors: int) -> float:
    units = (sensors + 1) // 2
    eng = FusionEngine(
        parse_clinic_config(config(units)), FusionSettings(site="bench", auto_calibrate=False)
    )
    t0 = time.perf_counter()
    for i, (u, s, payload) in enumerate(msgs):
        kind, x = batches.decode(payload)
        now = int(x["t_host_ns"][-1])
        eng.handle(u, s, kind, x, now_ns=now)
        if (i + 1) % sensors == 0:
            # One processing pass per round: every sensor's batch goes through at once.
            eng.tick(now)
            for o in eng.drain():
                if isinstance(o, OrientationOut):
                    batches.encode(batches.ORIENTATION, o.data)
                elif isinstance(o, SegmentOut):
                    batches.encode(batches.SEGMENT, o.data)
    return time.perf_counter() - t0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--seconds", type=float, default=10.0, help="data per sensor, s")
    p.add_argument("--batch", type=int, default=6, help="samples per batch")
    p.add_argument("--sensors", default="1,100,1000")
    a = p.parse_args()
    n = int(a.seconds * RATE_HZ)
    print(f"fusion throughput: {a.seconds:g} s at {RATE_HZ:g} Hz per sensor, batches of {a.batch}")
    print(f"{'sensors':>8} {'samples':>9} {'bare VQF k/s':>13} {'service k/s':>12} {'ratio':>6}")
    for sensors in [int(v) for v in a.sensors.split(",")]:
        msgs = messages(sensors, n, a.batch)
        total = sensors * n
        tb = run_baseline(msgs, sensors)
        ts = run_service(msgs, sensors)
        print(
            f"{sensors:>8} {total:>9} {total / tb / 1e3:>13.0f} {total / ts / 1e3:>12.0f} "
            f"{tb / ts:>6.2f}"
        )


if __name__ == "__main__":
    main()
