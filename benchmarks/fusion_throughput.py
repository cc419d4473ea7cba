"""Fusion throughput: samples/s through the fusion engine for 1, 100 and 1,000 sensors.

    python benchmarks/fusion_throughput.py [--seconds 3] [--warmup 0.5] [--rate 200000]
                                           [--sensors 1,100,1000] [--clinic 1000x60] [--repeat 3]
                                           [--pass-ms 20] [--drains 1] [--loss 0] [--cpu]

Offered load: `--rate` samples/s in total, split evenly over the sensors, processed in passes of
`process_interval_s` (20 ms) as `kinestream fusion` does. So per pass every sensor brings
ceil(rate x 0.02 / sensors) samples (1 sensor: 4000, 100: 40, 1000: 4), and its unit time runs
at that rate (200 kHz, 2 kHz, 200 Hz), so the reorder window, the stale
flush and the session clock see the timeline the service would. The last row is a realistic
clinic (`--clinic`, 1,000 sensors at 60 Hz = 60k samples/s: 1 or 2 samples per sensor and pass,
sensors out of phase). `--pass-ms` sets the pass length: the service's passes are 20 ms
while it keeps up and grow with its load (a pass gathers what arrived during the previous one),
so `--clinic 1000x60 --pass-ms 50` is the same clinic on a busy process. The samples reach
fusion as ingest publishes them: one bundle per ingest drain (`schemas.bundles`, every sensor's
samples of the drain in it), `--drains` drains per pass. 1 (the default) compares with the
figures of one message per sensor and pass in docs/benchmarks.md; ingest drains for at most
5 ms, so a 20 ms pass of a busy fusion gathers up to 4 (`--drains 4`: each sensor's samples
come in 4 pieces, about 11 µs more per sensor and pass).

Data: two sensors per unit (same frames), a slow tumble with gravity and a 47 µT field plus
noise; each unit's clock has its own offset and a drift of up to ±60 ppm; the host receive time
is the sample time + 0.5 ms + exponential network jitter (mean 1 ms).

"service" column: the whole engine path per pass, what the Zenoh edge runs minus the Zenoh
hop: for every ingest bundle `FusionEngine.handle_bundle` (bundle walk, identity check, route
lookup, inbox), then `FusionEngine.tick` (session clock, reorder buffer, VQF, segment
orientation, calibration ring), then the orientation and segment bundles of each
`drain_batches()` pass (`BatchesOut.bundles()`); with the service's GC settings
(`runtime.service.tune_gc`). "bare VQF"
column: `vqf.VQF(period).updateBatch(gyr, acc, mag)` on the same per-(sensor, pass) arrays,
made contiguous beforehand (the filter alone: the floor). Printed: samples/s of both (best of
--repeat runs each: the machine is shared), their ratio, and the time per (sensor, pass)
beyond VQF; sustained: the first --warmup seconds (filters measuring their period, buffers
filling) run untimed. The target is >= 200k samples/s in one process.
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass

import numpy as np
import vqf

from runtime.service import tune_gc
from schemas.batches import IMU
from schemas.bundles import BundleWriter
from schemas.config import parse_clinic_config
from services.fusion.engine import BatchesOut, FusionEngine
from services.fusion.settings import FusionSettings

SITE = "bench"
HOST0 = 1_700_000_000_000_000_000
PASS_S = FusionSettings(site=SITE).process_interval_s  # 0.02 s


@dataclass
class Load:
    """One row: `sensors` sensors sampling at `fs` Hz for `passes` passes."""

    name: str
    sensors: int
    fs: float
    passes: int
    # pass -> its ingest bundles, and pass -> [(sensor, gyr, acc, mag)] for the baseline
    msgs: list[list[bytes]]
    arrays: list[list[tuple[int, np.ndarray, np.ndarray, np.ndarray]]]
    samples: int  # in the timed passes
    warm: int  # passes run before the clock starts (filters start, buffers fill)


def unit_of(s: int) -> tuple[str, int]:
    return f"u{s // 2}", s % 2


def config(sensors: int) -> dict:
    """Two sensors per unit, one unit per bed (upper arm and forearm of one patient)."""
    beds = []
    for u in range((sensors + 1) // 2):
        seg = [("right_upper_arm", [0, 0, 90]), ("right_forearm", [180, 0, 90])]
        n = min(2, sensors - 2 * u)
        beds.append(
            {
                "id": f"bed-{u}",
                "patient": f"p-{u:04d}",
                "sensors": [
                    {"unit": f"u{u}", "sensor": k, "segment": seg[k][0], "mount_deg": seg[k][1]}
                    for k in range(n)
                ],
            }
        )
    return {"site": SITE, "auto_calibrate": False, "beds": beds}


def make_load(
    name: str,
    sensors: int,
    fs: float,
    seconds: float,
    *,
    warmup: float = 0.5,
    drains: int = 1,
    loss: float = 0.0,
    seed: int = 1,
) -> Load:
    """Per unit one frame stream at `fs` (t_us with clock offset and drift, host receive times
    with jitter), both sensors with their own motion and noise; cut into passes of PASS_S by
    sample time, each sensor out of phase by a random fraction of a sample; each pass into
    `drains` ingest bundles by sample time; each sample of each sensor lost with probability
    `loss` (the filter fills the holes: its irregular path)."""
    rng = np.random.default_rng(seed)
    loss_rng = np.random.default_rng(seed + 1)  # its own: loss 0 leaves the data as it was
    warm = round(warmup / PASS_S)
    passes = warm + max(1, round(seconds / PASS_S))
    per_pass = fs * PASS_S
    n = math.ceil(passes * per_pass) + 1
    units = (sensors + 1) // 2
    writers = [[BundleWriter() for _ in range(drains)] for _ in range(passes)]
    arrays: list[list[tuple[int, np.ndarray, np.ndarray, np.ndarray]]] = [[] for _ in range(passes)]
    total = 0
    t = np.arange(n) / fs  # true sample time, s
    for u in range(units):
        drift = rng.uniform(-60e-6, 60e-6)
        phase = rng.random()
        t_us = 5_000_000 * (u + 1) + np.rint(t * 1e6 * (1 + drift)).astype(np.int64)
        delay = 500_000 + rng.exponential(1e6, n).astype(np.int64)
        t_host = HOST0 + np.rint((t + phase / fs) * 1e9).astype(np.int64) + delay
        # Sample k goes with the pass its sample time falls in (phase: sensors out of step).
        cut = np.searchsorted(t + phase / fs, np.arange(passes + 1) * PASS_S)
        d_cut = np.searchsorted(t + phase / fs, np.arange(passes * drains + 1) * PASS_S / drains)
        for k in range(min(2, sensors - 2 * u)):
            x = IMU.empty(n)
            x["t_us"], x["t_host_ns"] = t_us, t_host
            x["seq"] = np.arange(n) % (1 << 32)
            w = 0.3 + 0.05 * k
            x["gyr"] = w * np.sin(t[:, None] * [0.7, 1.1, 1.3] + k) + 0.01 * rng.standard_normal(
                (n, 3)
            )
            x["acc"] = [0.0, 0.0, 9.81] + 0.02 * rng.standard_normal((n, 3))
            x["mag"] = [0.0, 25.0, -40.0] + 0.3 * rng.standard_normal((n, 3))
            s = 2 * u + k
            kept = loss_rng.random(n) >= loss if loss else np.ones(n, dtype=bool)
            for j in range(passes * drains):
                a, b = d_cut[j], d_cut[j + 1]
                if kept[a:b].any():
                    writers[j // drains][j % drains].add(IMU, f"u{u}", str(k), x[a:b][kept[a:b]])
            for p in range(passes):
                a, b = int(cut[p]), int(cut[p + 1])
                if not kept[a:b].any():
                    continue
                part = x[a:b][kept[a:b]]
                arrays[p].append(
                    (
                        s,
                        np.ascontiguousarray(part["gyr"]),
                        np.ascontiguousarray(part["acc"]),
                        np.ascontiguousarray(part["mag"]),
                    )
                )
                total += len(part) * (p >= warm)
    msgs = [[w.finish() for w in ws if len(w)] for ws in writers]
    return Load(name, sensors, fs, passes, msgs, arrays, total, warm)


clock = time.perf_counter  # --cpu: time.process_time


def pass_end_ns(p: int) -> int:
    """Host time at the end of pass p (the latest receive times of its samples are ~5 ms)."""
    return HOST0 + int((p + 1) * PASS_S * 1e9) + 10_000_000


def run_baseline(load: Load) -> float:
    filters = [vqf.VQF(1.0 / load.fs) for _ in range(load.sensors)]
    t0 = 0.0
    for p, items in enumerate(load.arrays):
        if p == load.warm:
            t0 = clock()
        for s, gyr, acc, mag in items:
            filters[s].updateBatch(gyr, acc, mag)
    return clock() - t0


def run_service(load: Load) -> tuple[float, int, int]:
    """Seconds, output samples, output bundle bytes of the timed passes."""
    eng = FusionEngine(
        parse_clinic_config(config(load.sensors)),
        FusionSettings(site=SITE, auto_calibrate=False),
    )
    handle = eng.handle_bundle
    out_bytes = out0 = 0
    t0 = 0.0
    for p, items in enumerate(load.msgs):
        if p == load.warm:
            t0, out0, out_bytes = clock(), eng.samples_out, 0
        now = pass_end_ns(p)
        for payload in items:
            handle(payload, now_ns=now)
        eng.tick(now)
        for o in eng.drain_batches():  # what the edge publishes: two bundles per pass
            if isinstance(o, BatchesOut):
                ori, seg = o.bundles()
                out_bytes += len(ori) + len(seg)
    dt = clock() - t0
    if eng.decode_errors or eng.unassigned:
        raise SystemExit(f"{load.name}: {eng.decode_errors} decode errors, {eng.unassigned} lost")
    return dt, eng.samples_out - out0, out_bytes


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--seconds", type=float, default=3.0, help="offered load timed per row, s")
    p.add_argument("--warmup", type=float, default=0.5, help="offered load before timing, s")
    p.add_argument("--rate", type=float, default=200_000.0, help="offered samples/s in total")
    p.add_argument("--sensors", default="1,100,1000", help="sensor counts at --rate")
    p.add_argument("--clinic", default="1000x60", help="SENSORSxHZ realistic row ('' = none)")
    p.add_argument("--repeat", type=int, default=3, help="runs per row; the best is printed")
    p.add_argument("--pass-ms", type=float, help="pass length, ms (default: the service's 20)")
    p.add_argument("--drains", type=int, default=1, help="ingest bundles per pass")
    p.add_argument("--loss", type=float, default=0.0, help="fraction of samples lost (random)")
    p.add_argument(
        "--cpu",
        action="store_true",
        help="time by this process's CPU time, not the wall clock (a loaded, shared machine)",
    )
    a = p.parse_args()
    if a.cpu:
        global clock
        clock = time.process_time
    if a.pass_ms:
        global PASS_S
        PASS_S = a.pass_ms / 1000.0
    loads = []
    for n in [int(v) for v in a.sensors.split(",") if v]:
        per = max(1, math.ceil(a.rate * PASS_S / n))
        loads.append((f"{n} x {per}/pass", n, per / PASS_S))
    if a.clinic:
        n, hz = a.clinic.lower().split("x")
        loads.append((f"clinic {n} x {float(hz):g} Hz", int(n), float(hz)))
    print(
        f"fusion throughput: {a.seconds:g} s of offered load per row (after {a.warmup:g} s of "
        f"warm-up), passes of {PASS_S * 1e3:g} ms of {a.drains} ingest bundles; k samples/s"
    )
    print(
        f"{'load (sensors x samples)':<26} {'samples':>9} {'bare VQF':>9} {'service':>9} "
        f"{'ratio':>6} {'µs/(sensor,pass)':>17} {'out':>6}"
    )
    for name, n, fs in loads:
        load = make_load(name, n, fs, a.seconds, warmup=a.warmup, drains=a.drains, loss=a.loss)
        tune_gc()  # as `kinestream fusion` does once it is set up
        # Best of --repeat (timeit's rule: slower runs measure the machine's other load).
        tb = min(run_baseline(load) for _ in range(a.repeat))
        runs = [run_service(load) for _ in range(a.repeat)]
        ts, out, _ = min(runs)
        over = (ts - tb) / sum(len(x) for x in load.arrays[load.warm :]) * 1e6
        print(
            f"{name:<26} {load.samples:>9} {load.samples / tb / 1e3:>9.0f} "
            f"{load.samples / ts / 1e3:>9.0f} {tb / ts:>6.2f} {over:>17.1f} "
            f"{out / load.samples:>6.3f}"
        )
    print(
        "ratio = service / bare VQF throughput; µs/(sensor,pass) = service minus VQF time per "
        "sensor and pass; out = output samples / input"
    )


if __name__ == "__main__":
    main()
