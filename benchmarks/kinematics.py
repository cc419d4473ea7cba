"""Kinematics throughput: joint-angle samples/s in one process, against a per-sample scipy loop.

    python benchmarks/kinematics.py [--samples 120000] [--baseline-samples 10000]
    python benchmarks/kinematics.py --mix [--beds 250] [--pass-ms 20] [--seconds 20] [--profile]
    python benchmarks/kinematics.py --service [--beds 250] [--seconds 8]
    python benchmarks/kinematics.py --session [--beds 100] [--seconds 120] [--window-s 10]
        [--baseline-tree DIR]
    python benchmarks/kinematics.py --analytics [--seconds 300] [--baseline-tree DIR]
        [--instructions]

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

`--mix`: the pipeline's message mix through the service's `loop.Loop` (everything but the
Zenoh hop, on a virtual monotonic clock): `--beds` beds of one unit of 2 sensors (right upper
arm, forearm) at 120 Hz doing elbow flexion and pronation repetitions, each bed's static
calibration first, then one segment bundle per fusion pass (`--pass-ms`: every bed's samples of
the pass in one message), the loop stepped at each arrival and at its own wake-ups (joint
angles, a big clinic's rounds at most every `round_period_ms`, and its 50 ms tick: timeouts,
functional calibration, live analytics, health). Prints the CPU per raw (segment) sample, what
each output kind cost in messages and bytes, the same work without the ticks (joints only: what
the tick adds), the loop with rounds not gathered (`round_period_ms` 0: a round per bundle, the
joint angles compared), and the per-sample scipy loop as the same-run baseline.
`--profile` adds cProfile's top functions of the mix.

`--service`: the same inbox published over Zenoh (loopback, explicit endpoints) to a real
`kinestream kinematics` process, paced to real time: the process's CPU per raw sample (from
/proc) against the loop in this process (what Zenoh, the inbox and publishing add), the joint
samples received, and the latency from a bundle's send to the joint message carrying its newest
sample.

`--session`: a long session, as a clinic's beds run for minutes: `--beds` beds (one unit of 2
sensors at 120 Hz) doing the simulator's Table 4 protocol (`simulate_session`: a few patterns,
each bed at its own phase, the ~66 s protocol over and over, so repetitions accumulate) for
`--seconds`, through `loop.Loop` as in `--mix` (fed one bundle per pass, built as it goes:
only the loop's steps are timed). Prints the CPU per raw sample in each `--window-s` of the
session (late windows against the first: what grows with the session) and the analytics
messages' size. `--baseline-tree DIR` (e.g. `git worktree add --detach /tmp/kin-base <commit>`)
runs the same session on that tree's code in a subprocess in the same run: the ratio per
window, and whether every Analytics payload is byte-identical (sha256 of them in order) and
the joint angles too.

`--analytics`: the live analytics of one elbow alone (`JointAnalytics`, the Table 4 angles
with noise, looped for `--seconds`), as the service runs them: a push per 25 ms round, a
digest and an Analytics payload per second. Prints the CPU per second of session of pushes,
digest and payload, over the first and the last 30 s, for this tree and `--baseline-tree`
(least of `--repeat` runs, subprocesses alternated). `--instructions`: instructions instead
(valgrind cachegrind: two sessions minus none, the same on a busy host).
"""

from __future__ import annotations

import argparse
import gc
import hashlib
import inspect
import os
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

# `--tree DIR`: the services of another checkout (a baseline in `--session`).
sys.path.insert(0, sys.argv[sys.argv.index("--tree") + 1] if "--tree" in sys.argv[:-1]
                else str(Path(__file__).resolve().parents[1]))  # fmt: skip

from schemas import bundles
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


MIX_RATE_HZ = 120.0


def static_calibration(bed: str, t_ns: int):
    """A good static calibration of the bed's two sensors (fusion's message, with the window
    evidence kinematics grades), built once by fusion's own code."""
    from schemas.messages import Calibration
    from services.fusion.calibration import SensorWindow, calibrate_bed

    n, g = 120, 9.80665
    t = t_ns - 2_000_000_000 + (np.arange(n) / 60 * 1e9).astype(np.int64)
    true = Rotation.from_euler("x", 90, degrees=True)
    ws = [
        SensorWindow(
            unit="u1",
            sensor=k,
            segment=seg,
            mount=from_rotation(Rotation.identity()),
            t_ns=t,
            quat=from_rotation(true * Rotation.identity()) * np.ones((n, 1)),
            acc=true.inv().apply(np.tile([0.0, 0.0, g], (n, 1))),
            gyr=np.zeros((n, 3)),
            mag=true.inv().apply(np.tile([0.0, 25.0, -40.0], (n, 1))),
            bias=np.zeros((n, 3)),
            period_s=1 / 60,
        )
        for k, seg in enumerate((UP, FORE))
    ]
    res = calibrate_bed(ws, [w.name for w in ws], reference=FORE, start_ns=int(t[0]),
                        end_ns=int(t[-1]))  # fmt: skip
    assert res.ok, res.reason
    return Calibration(site="bench", bed=bed, t_ns=int(t[-1]), ok=True, method="static",
                       trigger="auto", sensors=res.sensors, reference=res.reference)  # fmt: skip


def mix_messages(beds: int, pass_ms: float, seconds: float) -> tuple[list, int]:
    """The inbox of `--mix` in arrival order: (now_ns, (kind, key, payload)); and the number
    of raw (segment) samples. Each bed's elbow flexes 0-120 degrees every 3 s and pronates
    +-60 degrees every 4 s (repetitions accumulate as in a session), phases spread over beds;
    the beds' frames are staggered within a period, a pass takes the frames of its window."""
    from schemas import keys

    n = int(seconds * MIX_RATE_HZ)
    t_s = np.arange(n) / MIX_RATE_HZ
    t0 = 1_700_000_000_000_000_000
    period_ns = int(1e9 / MIX_RATE_HZ)
    cal = static_calibration("bed-0", t0)
    out: list = []
    qs = []
    for bed in range(beds):
        ph = bed * 0.37
        up = Rotation.from_rotvec(
            0.3 * np.column_stack([np.sin(0.3 * t_s + ph), np.sin(0.2 * t_s), 0 * t_s])
        )
        flex = np.deg2rad(60.0) * (1 - np.cos(2 * np.pi * t_s / 3.0 + ph))
        pron = np.deg2rad(60.0) * np.sin(2 * np.pi * t_s / 4.0 + ph)
        rel = Rotation.from_euler("ZXY", np.column_stack([flex, 0 * t_s, pron]))
        qs.append((from_rotation(up), from_rotation(up * rel)))
        b = f"bed-{bed}"
        c = cal.model_copy(update={"bed": b})
        out.append((t0, ("calibration", keys.bed_calibration("bench", b), c.to_bytes())))
    t_ns = t0 + (t_s * 1e9).astype(np.int64)
    stagger = [bed * period_ns // beds for bed in range(beds)]
    pass_ns = int(pass_ms * 1e6)
    key = keys.data("bench", "segment", "0")
    lo = np.zeros(beds, dtype=np.int64)
    now = t0 + pass_ns
    while now <= t_ns[-1] + pass_ns:
        w = BundleWriter()
        for bed in range(beds):
            hi = int(np.searchsorted(t_ns + stagger[bed], now, side="right"))
            if hi <= lo[bed]:
                continue
            for seg, q in zip((UP, FORE), qs[bed], strict=True):
                x = SEGMENT.empty(hi - lo[bed])
                x["t_ns"] = t_ns[lo[bed] : hi] + stagger[bed]
                x["quat"], x["flags"] = q[lo[bed] : hi], FLAG_CALIBRATED
                w.add(SEGMENT, f"bed-{bed}", seg, x)
            lo[bed] = hi
        if len(w):
            out.append((now, ("segment", key, w.finish())))
        now += pass_ns
    return out, 2 * n * beds


class _Sink:
    """The edge's `Publishers.put_all`: counts messages and bytes per output kind."""

    def __init__(self) -> None:
        self.msgs: dict[str, list[int]] = {}
        self.joints = hashlib.sha256()  # of every joint bundle, in order (the same code or not)
        self.data: list[bytes] = []  # the joint bundles (decoded after the timing)

    def __call__(self, out) -> None:
        for key, payload in out:
            parts = key.split("/")
            kind = parts[2] if parts[2] in ("data", "health") else parts[-1]
            m = self.msgs.setdefault(kind, [0, 0])
            m[0] += 1
            m[1] += len(payload)
            if kind == "data":
                self.joints.update(payload)
                self.data.append(payload)

    def angles_digest(self) -> str:
        """sha256 of every joint stream's samples in order, whatever the bundles they came in
        (rounds of several passes give other bundles, the same angles)."""
        streams: dict[tuple[str, str], list[bytes]] = {}  # (bed, joint) -> its samples
        for payload in self.data:
            for st in bundles.decode_streams(payload):
                streams.setdefault((st.owner, st.name), []).append(st.samples.tobytes())
        h = hashlib.sha256()
        for k in sorted(streams):
            h.update(repr(k).encode())
            h.update(b"".join(streams[k]))
        return h.hexdigest()[:16]


def mix(
    msgs: list,
    *,
    ticks: bool = True,
    shed: bool = False,
    profile: bool = False,
    settings: dict | None = None,
) -> tuple[float, _Sink, object]:
    """CPU s of the `--mix` inbox through `Loop` (stepped at each arrival and at its own
    wake-ups, `Loop.due_ns`: ticks, gathered rounds; `ticks=False`: the engine's `process`
    per bundle only; `shed`: every message as if it had waited past
    `shed_analytics_after_ms`, so live analytics are shed; `settings` more
    KinematicsSettings), the sink, and the loop."""
    import cProfile
    import pstats
    import queue

    from services.kinematics.loop import Loop

    clock = [msgs[0][0]]
    sink = _Sink()
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    late_ns = 10**12 if shed else 0  # the receive time the edge stamps, this long ago
    clocks = {"mono_ns": lambda: clock[0]}
    if "wall_ns" in inspect.signature(Loop).parameters:  # (not in a version before it)
        clocks["wall_ns"] = lambda: clock[0] + late_ns
    loop = Loop(Engine(KinematicsSettings(site="bench", **(settings or {}))), inbox, sink, **clocks)
    wakes = hasattr(loop, "due_ns")  # (not in a version before it: stepped at arrivals only)
    prof = cProfile.Profile() if profile else None
    gc.collect()
    t0 = time.process_time()
    if prof:
        prof.enable()
    steps = []  # CPU ns of each step that computed: the longest is how long angles can pause
    for now, item in msgs:
        while ticks and wakes and (due := loop.due_ns()) < now:  # its timeouts before this
            clock[0] = max(clock[0], due)
            c, r = time.thread_time_ns(), loop.rounds
            loop.step(timeout_s=0)
            if loop.rounds != r:
                steps.append(time.thread_time_ns() - c)
        clock[0] = now
        inbox.put((*item, now))
        if ticks:
            c, r = time.thread_time_ns(), getattr(loop, "rounds", 0)
            loop.step(timeout_s=0)
            if item[0] == "segment" and (not wakes or loop.rounds != r):
                steps.append(time.thread_time_ns() - c)
        else:
            loop._segments([item[2]], now_ns=now) if item[0] == "segment" else loop.handle(
                *item, now_ns=now
            )
            sink(loop.engine.process(now_ns=now))
    if ticks and wakes:
        loop.flush()  # the round gathered last (as the service does when it stops)
    if prof:
        prof.disable()
    cpu = time.process_time() - t0
    loop.steps_ms = np.array(steps) / 1e6 if steps else np.zeros(1)
    if prof:
        pstats.Stats(prof).sort_stats("tottime").print_stats(25)
    return cpu, sink, loop


def mix_main(a) -> int:
    msgs, raw = mix_messages(a.beds, a.pass_ms, a.seconds)
    data = make_data(a.baseline_samples)
    base = max(baseline(data[1], data[3]) for _ in range(a.repeat))
    segs = sum(1 for _, m in msgs if m[0] == "segment")
    print(
        f"kinematics, pipeline mix: {a.beds} beds x 2 sensors x {MIX_RATE_HZ:.0f} Hz, one segment"
        f" bundle per {a.pass_ms:g} ms pass ({segs} bundles), {a.seconds:g} s of data,"
        f" {raw:,} raw samples"
    )
    modes = [
        ("joints only (no ticks)", {"ticks": False}),
        ("loop, analytics shed", {"shed": True}),
        ("loop with ticks", {"profile": a.profile}),
    ]
    if "round_period_ms" in KinematicsSettings.model_fields:  # (not in a version before it)
        modes.append(("loop, rounds not gathered", {"settings": {"round_period_ms": 0}}))
    best: dict[str, tuple] = {}
    for _ in range(a.repeat):  # interleaved; the least CPU of each (the least disturbed)
        for name, kw in modes:
            cpu, sink, loop = mix(msgs, **kw)
            if name not in best or cpu < best[name][0]:
                best[name] = (cpu, sink, loop.engine, loop)
    print(f"{'row':26} {'CPU s':>7} {'us/raw sample':>14} {'/ scipy loop':>13} {'angles':>9}")
    for name, (cpu, _, e, _) in best.items():
        angles = sum(b.angles_out for b in e.beds.values())
        us = cpu / raw * 1e6
        print(f"{name:26} {cpu:7.2f} {us:14.2f} {us * base / 1e6:13.3f} {angles:9,}")
    print(f"baseline: per-sample scipy loop {base:,.0f} samples/s ({1e6 / base:.1f} us/sample)")
    print(f"analytics shed in the shed row: {best['loop, analytics shed'][2].analytics_shed}")
    steps = best["loop with ticks"][3].steps_ms
    print(
        f"loop with ticks, CPU per step taking a bundle (ms): median {np.median(steps):.1f},"
        f" p99 {np.percentile(steps, 99):.1f}, max {steps.max():.1f}"
    )
    cpu, sink, e, _ = best["loop with ticks"]
    print("outputs of the loop:", ", ".join(
        f"{k} {n:,} msgs {b / 1e6:.1f} MB" for k, (n, b) in sorted(sink.msgs.items())))  # fmt: skip
    print(
        f"analytics shed: {e.analytics_shed}; joint bundles sha256 {sink.joints.hexdigest()[:16]}"
        f"; joint angles (each stream's samples in order) sha256 {sink.angles_digest()}"
    )
    loop = best["loop with ticks"][3]
    print(f"rounds (joint-angle passes) of the loop with ticks: {getattr(loop, 'rounds', '-')}")
    if "loop, rounds not gathered" in best:
        _, s0, _, l0 = best["loop, rounds not gathered"]
        same = "identical" if s0.angles_digest() == sink.angles_digest() else "DIFFERENT"
        print(f"rounds not gathered: {l0.rounds} rounds, joint angles {same}")
    return 0


def _cpu_s(pid: int) -> float:
    """utime + stime of a process, s (/proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def service_main(a) -> int:
    """`--service`: the `--mix` inbox published over Zenoh (loopback, explicit endpoints) to a
    real `kinestream kinematics` process, paced to real time; its CPU per raw sample, against
    the same messages through `Loop` in this process (the row "loop with ticks")."""
    import threading

    from _local import free_port, start, stop_all, wait_until

    from runtime.transport import ZenohSettings, declare_publisher, open_session
    from schemas import keys

    msgs, raw = mix_messages(a.beds, a.pass_ms, a.seconds)
    data = make_data(a.baseline_samples)
    base = baseline(data[1], data[3])
    cpu_loop, _, _ = mix(msgs)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = open_session(ZenohSettings(listen=[endpoint], connect=[]))
    got: list[tuple[int, int, int]] = []  # (receive ns, joint samples, newest t_ns)
    health: list[bytes] = []
    lock = threading.Lock()

    def on_joint(sample) -> None:
        now = time.time_ns()
        streams = bundles.decode_streams(sample.payload.to_bytes())
        with lock:
            got.append((now, sum(len(x.samples) for x in streams),
                        max(int(x.samples["t_ns"].max()) for x in streams)))  # fmt: skip

    subs = [
        session.declare_subscriber(keys.data_any("bench", "joint"), on_joint),
        session.declare_subscriber(
            keys.health("bench", "kinematics", "0"),
            lambda s: health.append(s.payload.to_bytes()),
        ),
    ]
    env = dict(os.environ, KINESTREAM_ZENOH_CONNECT=endpoint,
               KINESTREAM_ZENOH_LISTEN="tcp/127.0.0.1:0")  # fmt: skip
    log = Path(a.log)
    proc = start(["kinematics", "--site", "bench", "--log-level", "WARNING"], log, env=env)
    try:
        wait_until(lambda: bool(health), 60.0, "the kinematics process's health report")
        pubs = {k: declare_publisher(session, k) for k in {m[1][1] for m in msgs}}
        wait_until(lambda: all(p.matching_status.matching for p in pubs.values()), 20.0, "routes")
        segs = [(now, item) for now, item in msgs if item[0] == "segment"]
        for _, (_, key, payload) in (m for m in msgs if m[1][0] != "segment"):
            pubs[key].put(payload)
        time.sleep(1.0)  # the calibrations in (not timed; a second of idle cost below)
        nows = np.array([now for now, _ in segs], np.int64)
        expected = raw // 2  # one elbow sample per frame
        cpu0, t0 = _cpu_s(proc.pid), time.monotonic_ns()
        wall0 = time.time_ns()
        for now, (_, key, payload) in segs:
            due = t0 + int(now - nows[0])
            delay = (due - time.monotonic_ns()) / 1e9
            if delay > 0:
                time.sleep(delay)
            pubs[key].put(payload)
        sent_s = (time.monotonic_ns() - t0) / 1e9
        count = lambda: sum(n for _, n, _ in got)  # noqa: E731
        last = [-1]

        def drained() -> bool:  # every angle in, or nothing new for a second
            n = count()
            done = n >= expected or n == last[0]
            last[0] = n
            return done

        while not drained():
            time.sleep(1.0)
        cpu = _cpu_s(proc.pid) - cpu0
        window_s = (time.monotonic_ns() - t0) / 1e9
    finally:
        stop_all([proc])
        for sub in subs:
            sub.undeclare()
        session.close()
    # Latency: receive time - when the bundle that carried the message's newest sample was
    # sent (its pass: the first at or after the sample's time).
    rx = np.array([r for r, _, _ in got], np.int64)
    newest = np.array([t for _, _, t in got], np.int64)
    sent_at = wall0 + (nows[np.minimum(np.searchsorted(nows, newest), len(nows) - 1)] - nows[0])
    lat_ms = (rx - sent_at) / 1e6
    us, us_loop = cpu / raw * 1e6, cpu_loop / raw * 1e6
    print(
        f"kinematics service: {a.beds} beds x 2 sensors x {MIX_RATE_HZ:.0f} Hz"
        f" ({raw / a.seconds:,.0f} raw samples/s), one bundle per {a.pass_ms:g} ms pass, sent"
        f" in {sent_s:.1f} s, CPU counted over {window_s:.1f} s"
    )
    print(f"joint samples received {count():,} of {expected:,} in {len(got)} messages")
    print(f"service CPU {cpu:.2f} s = {us:.2f} us per raw sample ({100 * cpu / window_s:.0f} % of"
          f" a core); the loop in-process {us_loop:.2f} us; ratio {us / us_loop:.2f}")  # fmt: skip
    print(
        f"latency bundle sent -> joint message received: p50 {np.percentile(lat_ms, 50):.1f}"
        f" ms, p99 {np.percentile(lat_ms, 99):.1f} ms (of the message's newest sample)"
    )
    print(f"baseline: per-sample scipy loop {base:,.0f} samples/s ({1e6 / base:.1f} us/sample)")
    return 0


SESSION_PATTERNS = 4  # simulated Table 4 sessions the beds share (each at its own phase)


def session_motion(patterns: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """(q_upper_arm, q_forearm) (N, 4) wxyz of `patterns` simulated Table 4 sessions at
    120 Hz (truth segment orientations; each starts and ends in the still pose, so it loops)."""
    from services.simulator.core import simulate_session

    out = []
    for p in range(patterns):
        s = simulate_session(rate_hz=MIX_RATE_HZ, seed=100 + p, clock_drift_ppm=0.0)
        out.append((s.segment_quat[UP][:-1], s.segment_quat[FORE][:-1]))
    return out


def session_messages(beds: int, pass_ms: float, seconds: float):
    """The `--session` inbox, built as it is taken: (now_ns, (kind, key, payload), raw samples),
    each bed's static calibration first, then one segment bundle per pass (every bed's frames
    of it)."""
    from schemas import keys

    motion = session_motion(SESSION_PATTERNS)
    t0 = 1_700_000_000_000_000_000
    period_ns = round(1e9 / MIX_RATE_HZ)
    cal = static_calibration("bed-0", t0)
    for bed in range(beds):
        b = f"bed-{bed}"
        c = cal.model_copy(update={"bed": b})
        yield t0, ("calibration", keys.bed_calibration("bench", b), c.to_bytes()), 0
    n = int(seconds * MIX_RATE_HZ)
    stagger = np.array([bed * period_ns // beds for bed in range(beds)], np.int64)
    # Bed b: pattern b % P from frame `phase[b]` on (its own point of the protocol).
    phase = [(bed * 977) % len(motion[bed % SESSION_PATTERNS][0]) for bed in range(beds)]
    pass_ns = int(pass_ms * 1e6)
    key = keys.data("bench", "segment", "0")
    lo = np.zeros(beds, np.int64)
    now = t0 + pass_ns
    last = t0 + (n - 1) * period_ns + int(stagger[-1])
    while now <= last + pass_ns:
        w = BundleWriter()
        lo0 = lo.copy()
        # frames k with t0 + k * period + stagger <= now
        his = np.minimum((now - t0 - stagger) // period_ns + 1, n)
        for bed in range(beds):
            hi = int(his[bed])
            if hi <= lo[bed]:
                continue
            k = np.arange(lo[bed], hi)
            qu, qf = motion[bed % SESSION_PATTERNS]
            i = (k + phase[bed]) % len(qu)
            for seg, q in ((UP, qu), (FORE, qf)):
                x = SEGMENT.empty(len(k))
                x["t_ns"] = t0 + k * period_ns + stagger[bed]
                x["quat"], x["flags"] = q[i], FLAG_CALIBRATED
                w.add(SEGMENT, f"bed-{bed}", seg, x)
            lo[bed] = hi
        if len(w):
            yield now, ("segment", key, w.finish()), int(2 * (his - np.minimum(lo0, his)).sum())
        now += pass_ns


def session(a) -> dict:
    """`--session` on this process's tree: CPU s per window, messages, and digests."""
    import queue

    from services.kinematics.loop import Loop

    msgs = session_messages(a.beds, a.pass_ms, a.seconds)
    now0, first, _ = next(msgs)
    clock = [now0]
    sink = _Sink()
    ana = hashlib.sha256()  # every Analytics payload in order
    ana_n, ana_bytes = [], []  # per window: analytics messages and bytes

    burst = [0]  # the most analytics messages one output of the loop carried (a tick's)

    def put(out) -> None:
        sink(out)
        n = 0
        for key, payload in out:
            if key.endswith("/analytics"):
                ana.update(payload)
                n += 1
                ana_bytes[-1] += len(payload)
        ana_n[-1] += n
        burst[0] = max(burst[0], n)

    # The CPU of the live analytics (each bed's snapshots of the period: its joints' queued
    # digests, the messages and their bytes), per window, within the loop's.
    ana_cpu: list[int] = []
    analytics = Engine._analytics

    def timed(self, bed: str):
        c = time.thread_time_ns()
        out = analytics(self, bed)
        ana_cpu[-1] += time.thread_time_ns() - c
        return out

    Engine._analytics = timed
    # Likewise the segment intake (each round's bundles decoded and pushed to the beds).
    intake_cpu: list[int] = []
    intake = Engine.on_segment_bundles

    def timed_intake(self, payloads, *, now_ns: int):
        c = time.thread_time_ns()
        out = intake(self, payloads, now_ns=now_ns)
        intake_cpu[-1] += time.thread_time_ns() - c
        return out

    Engine.on_segment_bundles = timed_intake
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    loop = Loop(Engine(KinematicsSettings(site="bench")), inbox, put,
                mono_ns=lambda: clock[0], wall_ns=lambda: clock[0])  # fmt: skip
    window_ns = int(a.window_s * 1e9)
    cpu: list[int] = []  # thread CPU ns of the loop's steps per window of session time
    raw: list[int] = []  # raw samples fed per window
    gc.collect()

    def step(now: int) -> None:
        w = (now - now0) // window_ns
        while len(cpu) <= w:
            cpu.append(0)
            raw.append(0)
            ana_n.append(0)
            ana_bytes.append(0)
            ana_cpu.append(0)
            intake_cpu.append(0)
        c = time.thread_time_ns()
        loop.step(timeout_s=0)
        cpu[-1] += time.thread_time_ns() - c

    import itertools

    for now, item, n_raw in itertools.chain([(now0, first, 0)], msgs):
        while (due := loop.due_ns()) < now:
            clock[0] = max(clock[0], due)
            step(clock[0])
        clock[0] = now
        inbox.put((*item, now))
        step(now)
        raw[-1] += n_raw
    c = time.thread_time_ns()
    loop.flush()
    cpu[-1] += time.thread_time_ns() - c
    return {
        "cpu_ns": cpu,
        "raw": raw,
        "analytics_cpu_ns": ana_cpu,
        "intake_cpu_ns": intake_cpu,
        "analytics_msgs": ana_n,
        "analytics_burst": burst[0],
        "analytics_bytes": ana_bytes,
        "analytics_sha256": ana.hexdigest()[:16],
        "angles_sha256": sink.angles_digest(),
        "angles": sum(b.angles_out for b in loop.engine.beds.values()),
    }


def session_main(a) -> int:
    import json
    import subprocess

    if a.json:
        print(json.dumps(session(a)))
        return 0
    # Both trees in subprocesses, alternated (`--repeat`): the least CPU of each window.
    trees = {"this tree": str(Path(__file__).resolve().parents[1])}
    if a.baseline_tree:
        trees["baseline"] = a.baseline_tree
    rows: dict[str, dict] = {}
    for _ in range(a.repeat):
        for name, tree in trees.items():
            cmd = [sys.executable, __file__, "--session", "--json", "--tree", tree]
            cmd += ["--beds", str(a.beds), "--seconds", str(a.seconds), "--window-s",
                    str(a.window_s), "--pass-ms", str(a.pass_ms)]  # fmt: skip
            res = subprocess.run(cmd, check=True, capture_output=True, text=True)
            r = json.loads(res.stdout)
            if name in rows:
                r["cpu_ns"] = [
                    min(x, y) for x, y in zip(r["cpu_ns"], rows[name]["cpu_ns"], strict=True)
                ]
            rows[name] = r
    print(
        f"kinematics, long session: {a.beds} beds x 2 sensors x {MIX_RATE_HZ:.0f} Hz, simulated"
        f" Table 4 protocol ({SESSION_PATTERNS} patterns, looped), one bundle per {a.pass_ms:g}"
        f" ms pass, {a.seconds:g} s; CPU per raw sample (us) per {a.window_s:g} s window"
    )
    names = list(rows)
    two = len(names) == 2
    head = f"{'window s':>10}" + "".join(f" {n:>10}" for n in names) + (" ratio" if two else "")
    head += " | analytics: us/msg" + "".join(f" {n:>10}" for n in names)
    print(head + (" ratio" if two else "") + f" {'msgs':>6} {'kB/msg':>7}")
    ref = rows[names[0]]
    for w in range(len(ref["cpu_ns"]) - 1):  # (the last: the flush after the data)
        us = [r["cpu_ns"][w] / 1e3 / max(r["raw"][w], 1) for r in rows.values()]
        n, b = ref["analytics_msgs"][w], ref["analytics_bytes"][w]
        ana = [r["analytics_cpu_ns"][w] / 1e3 / max(n, 1) for r in rows.values()]
        line = f"{w * a.window_s:4g}-{(w + 1) * a.window_s:<5g}" + "".join(
            f" {u:10.3f}" for u in us
        )
        line += f" {us[0] / us[1]:5.2f}" if two else ""
        line += " |" + " " * 18 + "".join(f" {u:10.1f}" for u in ana)
        line += f" {ana[0] / ana[1]:5.2f}" if two else ""
        print(line + f" {n:6,} {b / max(n, 1) / 1e3:7.1f}")
    for name, r in rows.items():
        cpu, raw = r["cpu_ns"], r["raw"]
        first, last = cpu[0] / raw[0], cpu[-2] / raw[-2]
        tot = sum(cpu) / 1e3 / sum(raw)
        share = sum(r["analytics_cpu_ns"]) / sum(cpu)
        intake = sum(r["intake_cpu_ns"]) / sum(cpu)
        intake_us = sum(r["intake_cpu_ns"]) / 1e3 / sum(raw)
        print(
            f"{name}: {tot:.3f} us per raw sample over the session ({100 * share:.1f} % live"
            f" analytics, {100 * intake:.1f} % segment intake: {intake_us:.3f} us per raw"
            f" sample); the last full window / the first {last / first:.2f};"
            f" {r['angles']:,} angles; at most {r['analytics_burst']} analytics messages in one"
            f" output of the loop; analytics sha256"
            f" {r['analytics_sha256']}; joint angles sha256 {r['angles_sha256']}"
        )
    if len(names) == 2:
        same = [k for k in ("analytics_sha256", "angles_sha256") if rows[names[0]][k] ==
                rows[names[1]][k]]  # fmt: skip
        print(f"identical to the baseline: {', '.join(same) or 'nothing'}")
    return 0


def analytics_run(a) -> dict:
    """`--analytics` on this process's tree: ns per second of session (pushes, digest,
    payload) over the first and the last 30 s; `a.runs` sessions (0: the data only)."""
    from services.kinematics.analytics import JointAnalytics
    from services.simulator.protocol_table4 import build_protocol

    pr = build_protocol(rng=np.random.default_rng(1))
    t = np.arange(0, a.seconds, 1 / MIX_RATE_HZ)
    f, p = pr.angles(t % pr.duration_s)
    noise = np.random.default_rng(0).normal(scale=0.3, size=(len(t), 2))
    rad = np.deg2rad(np.column_stack([f, p, 0 * t]) + np.column_stack([noise, 0 * t]))
    t_ns = (t * 1e9).astype(np.int64)
    per = int(MIX_RATE_HZ) // 40  # samples per 25 ms round
    rounds = [(t_ns[i : i + per], rad[i : i + per]) for i in range(0, len(t), per)]
    cpu = np.zeros((2, 3), np.int64)  # (first, last 30 s) x (pushes, digest, payload)
    out = {}
    clock = time.thread_time_ns
    for _ in range(a.runs):
        ja = JointAnalytics(side="right", joint="elbow")
        payload = getattr(ja, "payload", None)  # (not in a version before it)
        h = hashlib.sha256()
        for k in range(0, len(rounds), 40):
            c0 = clock()
            for x, y in rounds[k : k + 40]:
                ja.push(x, y)
            c1 = clock()
            ja.digest()
            c2 = clock()
            b = payload(site="s", bed="b") if payload else ja.snapshot(site="s", bed="b").to_bytes()
            c3 = clock()
            h.update(b)
            s_ = k // 40
            w = 0 if s_ < 30 else 1 if s_ >= a.seconds - 30 else None
            if w is not None:
                cpu[w] += (c1 - c0, c2 - c1, c3 - c2)
        out = {"sha256": h.hexdigest()[:16], "bytes": len(b),
               "reps": sum(len(tr.repetitions) for tr in ja.trackers)}  # fmt: skip
    out["ns_per_s"] = (cpu / 30 / max(a.runs, 1)).tolist()
    return out


def analytics_main(a) -> int:
    import json
    import subprocess

    if a.json:
        print(json.dumps(analytics_run(a)))
        return 0
    trees = {"this tree": str(Path(__file__).resolve().parents[1])}
    if a.baseline_tree:
        trees["baseline"] = a.baseline_tree
    args = ["--analytics", "--json", "--seconds", str(a.seconds)]
    rows: dict[str, dict] = {}
    for _ in range(1 if a.instructions else a.repeat):
        for name, tree in trees.items():
            cmd = [sys.executable, __file__, *args, "--tree", tree]
            if not a.instructions:
                r = json.loads(subprocess.run(cmd, check=True, capture_output=True,
                                              text=True).stdout)  # fmt: skip
                if name in rows:
                    r["ns_per_s"] = np.minimum(r["ns_per_s"], rows[name]["ns_per_s"]).tolist()
                rows[name] = r
                continue
            ir = []
            for runs in (0, 2):
                vg = ["valgrind", "--tool=cachegrind", "--cache-sim=no",
                      "--cachegrind-out-file=/dev/null"]  # fmt: skip
                res = subprocess.run([*vg, *cmd, "--runs", str(runs)], check=True,
                                     capture_output=True, text=True)  # fmt: skip
                line = next(x for x in res.stderr.splitlines() if "I   refs" in x)
                ir.append(int(line.split()[-1].replace(",", "")))
                rows[name] = json.loads(res.stdout)
            # All of both sessions: per second of session over the whole of it.
            rows[name]["ir_per_s"] = (ir[1] - ir[0]) / 2 / a.seconds
    unit = "instructions" if a.instructions else "CPU us"
    print(f"kinematics live analytics of one elbow, {a.seconds:g} s of the Table 4 protocol"
          f" (looped): {unit} per second of session")  # fmt: skip
    for name, r in rows.items():
        if a.instructions:
            line = f"{r['ir_per_s']:,.0f} instructions per second of session"
        else:
            (p0, d0, s0), (p1, d1, s1) = (np.array(x) / 1e3 for x in r["ns_per_s"])
            line = (f"first 30 s: pushes {p0:.1f}, digest {d0:.1f}, payload {s0:.1f};"
                    f" last 30 s: pushes {p1:.1f}, digest {d1:.1f}, payload {s1:.1f}")  # fmt: skip
        print(f"{name:>10}: {line}; {r['reps']} repetitions, the last payload {r['bytes']:,} B,"
              f" payloads sha256 {r['sha256']}")  # fmt: skip
    if len(rows) == 2:
        r0, r1 = rows.values()
        if a.instructions:
            print(f"ratio this tree / baseline: {r0['ir_per_s'] / r1['ir_per_s']:.3f}")
        else:
            x0, x1 = np.array(r0["ns_per_s"]), np.array(r1["ns_per_s"])
            r_first, r_last = x0[0].sum() / x1[0].sum(), x0[1].sum() / x1[1].sum()
            print(f"ratio this tree / baseline, all three: first 30 s {r_first:.3f},"
                  f" last 30 s {r_last:.3f}")  # fmt: skip
        same = "identical" if r0["sha256"] == r1["sha256"] else "DIFFERENT"
        print(f"Analytics payloads: {same}")
    return 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--samples", type=int, default=120_000, help="joint samples per row")
    p.add_argument("--baseline-samples", type=int, default=10_000)
    p.add_argument("--mix", action="store_true", help="the pipeline's message mix (see above)")
    p.add_argument("--beds", type=int, default=250)
    p.add_argument("--pass-ms", type=float, default=20.0, help="fusion's pass period")
    p.add_argument("--seconds", type=float, default=20.0, help="seconds of data")
    p.add_argument("--profile", action="store_true")
    p.add_argument("--repeat", type=int, default=1, help="runs of each mix row (least CPU)")
    p.add_argument("--service", action="store_true", help="the mix through a real process")
    p.add_argument("--log", default="/tmp/kinematics-bench.log", help="--service: its log")
    p.add_argument("--session", action="store_true", help="a long session (see above)")
    p.add_argument("--window-s", type=float, default=10.0, help="--session: CPU per window")
    p.add_argument("--baseline-tree", help="--session: also run this checkout's code")
    p.add_argument("--tree", help="import the services from this checkout")
    p.add_argument("--json", action="store_true", help="--session: the figures as JSON")
    p.add_argument("--analytics", action="store_true", help="one joint's analytics (see above)")
    p.add_argument("--instructions", action="store_true", help="--analytics: valgrind counts")
    p.add_argument("--runs", type=int, default=1, help="--analytics --json: sessions run")
    a = p.parse_args()
    if a.analytics:
        return analytics_main(a)
    if a.session:
        return session_main(a)
    if a.service:
        return service_main(a)
    if a.mix:
        return mix_main(a)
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
