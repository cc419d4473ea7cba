"""Kinematics throughput: joint-angle samples/s in one process, against a per-sample scipy loop.

    python benchmarks/kinematics.py [--samples 120000] [--baseline-samples 10000]

Data: one right elbow at 60 Hz, the upper arm and forearm on two units (timestamps 7 ms
apart), smoothly turning. Rows:
- baseline: per sample, `Rotation.from_quat(prox).inv() * Rotation.from_quat(dist)` then
  `.as_euler("ZXY")` (no alignment at all: a lower bound for any per-sample implementation);
- angles only: `angles.joint_angles` on whole arrays;
- pipeline, batch B, per M messages: `pipeline.BedKinematics.push` of alternating upper-arm /
  forearm batches of B samples and `process` after every M rounds: alignment (SLERP), angles,
  analytics and the functional-calibration accumulation, i.e. the service's core (B = 6 is
  fusion's 100 ms batch at 60 Hz; M = 1 is an idle service computing each message at once,
  M = 50 a busy one, which computes once its inbox is drained or every 20 ms);
- engine, batch B, per M: the same through `engine.Engine`, fed as fusion publishes: one segment
  bundle per round holding both segments' batches (bundle decode, the bed's worker lookup, the
  joint bundle of each `process`): everything but the Zenoh hop.
The target is >= 200k joint-angle samples/s in one process.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from schemas.batches import FLAG_CALIBRATED, SEGMENT
from schemas.bundles import BundleWriter
from schemas.quat import from_rotation, xyzw
from services.kinematics.angles import joint_angles
from services.kinematics.engine import Engine
from services.kinematics.pipeline import BedKinematics
from services.kinematics.settings import KinematicsSettings

RATE_HZ = 60.0
UP, FORE = "right_upper_arm", "right_forearm"


def make_data(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(t_up, q_up, t_fore, q_fore): n samples each, ns and (n, 4) wxyz."""
    t = np.arange(n) / RATE_HZ
    up = Rotation.from_rotvec(0.3 * np.column_stack([np.sin(0.3 * t), np.sin(0.2 * t), 0 * t]))
    flex = 1.2 * (1 - np.cos(0.8 * t))
    pron = 1.0 * np.sin(0.5 * t)
    rel = Rotation.from_euler("ZXY", np.column_stack([flex, 0 * t, pron]))
    t_ns = 1_700_000_000_000_000_000 + (t * 1e9).astype(np.int64)
    return t_ns + 7_000_000, from_rotation(up), t_ns, from_rotation(up * rel)


def baseline(qp: np.ndarray, qd: np.ndarray) -> float:
    t0 = time.perf_counter()
    for a, b in zip(xyzw(qp), xyzw(qd), strict=True):
        (Rotation.from_quat(a).inv() * Rotation.from_quat(b)).as_euler("ZXY")
    return len(qp) / (time.perf_counter() - t0)


def angles_only(qp: np.ndarray, qd: np.ndarray) -> float:
    t0 = time.perf_counter()
    joint_angles("elbow", "right", qp, qd)
    return len(qp) / (time.perf_counter() - t0)


def segment_batches(t: np.ndarray, q: np.ndarray, b: int) -> list[np.ndarray]:
    x = SEGMENT.empty(len(t))
    x["t_ns"], x["quat"] = t, q
    return [x[k : k + b] for k in range(0, len(x), b)]


def pipeline(data, b: int, every: int = 1) -> float:
    """`every`: process once per that many rounds (a backlog, as the service does under load)."""
    tu, qu, tf, qf = data
    ups, fores = segment_batches(tu, qu, b), segment_batches(tf, qf, b)
    bed = BedKinematics(site="bench", bed="bed-1")
    t0 = time.perf_counter()
    n = 0
    for k, (x, y) in enumerate(zip(ups, fores, strict=True)):
        bed.push(FORE, y, now_ns=0)
        bed.push(UP, x, now_ns=0)
        if k % every == every - 1:
            n += sum(len(out) for _, out in bed.process(now_ns=0))
    n += sum(len(out) for _, out in bed.process(now_ns=0, flush=True))
    dt = time.perf_counter() - t0
    assert n >= len(tf) - 1, n
    return n / dt


def engine(data, b: int, every: int = 1) -> float:
    tu, qu, tf, qf = data
    msgs = []
    for x, y in zip(segment_batches(tu, qu, b), segment_batches(tf, qf, b), strict=True):
        w = BundleWriter()
        w.add(SEGMENT, "bed-1", FORE, y)
        w.add(SEGMENT, "bed-1", UP, x)
        msgs.append(w.finish())
    eng = Engine(KinematicsSettings(site="bench"))
    t0 = time.perf_counter()
    for k, payload in enumerate(msgs):
        eng.on_segments(payload, now_ns=0)
        if k % every == every - 1:
            eng.process(now_ns=0)
    eng.tick(now_ns=0)
    dt = time.perf_counter() - t0
    return eng.beds["bed-1"].angles_out / dt


def clinic_bundles(n_frames: int, beds: int, per_bundle: int) -> tuple[list[bytes], list[int]]:
    """Fusion bundles of `beds` beds at 120 Hz (`per_bundle` beds' samples each, in arrival
    order) and their arrival times (ns): the same motion per bed, the beds' frames staggered."""
    rate = 120.0
    n = max(n_frames // beds, 2)
    t = np.arange(n) / rate
    up = Rotation.from_rotvec(0.3 * np.column_stack([np.sin(0.3 * t), np.sin(0.2 * t), 0 * t]))
    rel = Rotation.from_euler(
        "ZXY", np.column_stack([1.2 * (1 - np.cos(0.8 * t)), 0 * t, np.sin(0.5 * t)])
    )
    q_up, q_fore = from_rotation(up), from_rotation(up * rel)
    t_ns = 1_700_000_000_000_000_000 + (t * 1e9).astype(np.int64)
    arrivals = sorted((int(t_ns[k]) + bed * int(1e9 / rate / beds), bed, k)
                      for bed in range(beds) for k in range(n))  # fmt: skip
    payloads, nows = [], []
    for i in range(0, len(arrivals), per_bundle):
        w = BundleWriter()
        for _, bed, k in arrivals[i : i + per_bundle]:
            for seg, q in ((UP, q_up), (FORE, q_fore)):
                x = SEGMENT.empty(1)
                x["t_ns"], x["quat"], x["flags"] = t_ns[k], q[k], FLAG_CALIBRATED
                w.add(SEGMENT, f"bed-{bed}", seg, x)
        payloads.append(w.finish())
        nows.append(arrivals[min(i + per_bundle, len(arrivals)) - 1][0])
    return payloads, nows


def clinic(n_frames: int, beds: int, per_bundle: int) -> float:
    payloads, nows = clinic_bundles(n_frames, beds, per_bundle)
    eng = Engine(KinematicsSettings(site="bench"))
    next_tick = nows[0]
    t0 = time.perf_counter()
    for payload, now in zip(payloads, nows, strict=True):
        eng.on_segments(payload, now_ns=now)
        eng.process(now_ns=now)
        if now >= next_tick:
            eng.tick(now_ns=now)
            next_tick = now + 50_000_000
    dt = time.perf_counter() - t0
    return sum(b.angles_out for b in eng.beds.values()) / dt


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--samples", type=int, default=120_000, help="joint samples per row")
    p.add_argument("--baseline-samples", type=int, default=10_000)
    a = p.parse_args()
    data = make_data(a.samples)
    base = baseline(data[1][: a.baseline_samples], data[3][: a.baseline_samples])
    rows = [("baseline: per-sample scipy loop", base)]
    rows.append(("angles only (vectorised)", angles_only(data[1], data[3])))
    for b in (6, 60, 600):
        rows.append((f"pipeline, batch {b}, per message", pipeline(data, b)))
    rows.append(("pipeline, batch 6, per 50 messages", pipeline(data, 6, every=50)))
    for b, every in ((6, 1), (60, 1), (6, 50)):
        rows.append((f"engine, batch {b}, per {every} message(s)", engine(data, b, every)))
    n_clinic = min(a.samples, 48_000)
    for beds, per in ((20, 12), (20, 1), (250, 60)):
        rows.append((f"clinic, {beds} beds, {per} per bundle", clinic(n_clinic, beds, per)))
    print(f"kinematics throughput, one process, {a.samples} joint samples per row (target 200k/s)")
    print(f"{'path':34} {'samples/s':>12} {'us/sample':>10} {'x baseline':>11}")
    for name, rate in rows:
        print(f"{name:34} {rate:12,.0f} {1e6 / rate:10.2f} {rate / base:11.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
