"""Ingest cost and throughput: CPU per sample in-process and in a real process, samples/s flat out.

    python benchmarks/ingest.py [--seconds 3] [--sensors 1,2,17] [--paced-units 20]
                                [--drains 1,5,12,60,512] [--units 20] [--frames 300]
                                [--compare DIR] [--skip-flat] [--skip-paced] [--rounds 1]

    # issue 9's arm shape (250 beds x 1 unit x 2 sensors x 120 Hz, drains of ~600 datagrams
    # at its 20 ms batching window), in-process only, against an older tree:
    python benchmarks/ingest.py --units 250 --frames 120 --drains 150,300,600,1200 \
        --skip-paced --skip-flat --rounds 3 --compare /tmp/before

Three measurements, each for this tree and (with `--compare DIR`, e.g. a `git archive` of an
older commit) for another tree's ingest in the same run, so that the ratios are fair on a
shared machine:

- in-process: `Ingest.process` publishing into a list, fed pre-built datagrams (`--units`
  units x 2 sensors, kind R, 6 decimals, one datagram per unit frame, `--frames` frames) in
  drains of `--drains` datagrams; CPU µs per sample (process time, best of two). A drain of 1
  is what a receive loop that publishes every datagram at once does at low load; larger drains
  are what a batching window or load gives. `--rounds` repeats it, alternating the trees.
- paced: a real `kinestream ingest` process fed `--paced-units` units x 2 sensors x 120 Hz
  (one datagram per unit frame, paced to real time in 1 ms bursts) for `--seconds`; its CPU
  seconds (/proc) per sample delivered, samples per bundle, and the hold time: subscriber
  receive time minus the newest sample's `t_host_ns` (ingest's batching window + processing +
  Zenoh, p50/p99).
- flat out: a sender blasts pre-built datagrams of 1, 2 and 17 records over loopback for
  `--seconds`; a bare Python `recvfrom` + `split` loop, then the real ingest; samples/s counted
  from the bundles between the first and last received. Whatever a receiver cannot keep up
  with the kernel drops; "delivered" is the share of sent records that came out. Target:
  >= 100k samples/s by one ingest process.

The machine's cores are shared by sender, receiver and subscriber (and other users): absolute
figures are lower bounds; compare ratios within one run.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
from _local import ROOT, free_port

sys.path.insert(0, str(ROOT))

from runtime.transport import ZenohSettings, open_session
from schemas import keys
from schemas.bundles import iter_raw
from schemas.messages import IngestHealth, from_bytes

SITE = "bench"

# --- in-process -------------------------------------------------------------------------------
INPROC = r"""
import json, random, sys, time
from services.ingest.settings import IngestSettings
try:  # the pure core (since issue 10); before, the edge's class with a session
    from services.ingest.core import Ingest
    make = lambda s: Ingest(s)
except ImportError:
    from services.ingest.service import Ingest

    class Sink:
        def declare_publisher(self, key, **_):
            class P:
                def put(self, payload): pass
                def undeclare(self): pass
            return P()
    make = lambda s: Ingest(Sink(), s)

units, frames, drains = int(sys.argv[1]), int(sys.argv[2]), json.loads(sys.argv[3])
rng = random.Random(1)
dg = []
for k in range(frames):
    for u in range(units):
        lines = []
        for s in range(2):
            v = ",".join(f"{rng.uniform(-1, 1) * m:.6f}" for m in (1,) * 3 + (200,) * 3 + (40,) * 3)
            lines.append(f"IMC1,imocap-{u:04d},{s},{1000 + k},{10**11 + u * 1000 + k * 8333},R,{v}")
        dg.append("\n".join(lines).encode())
out = {}
for d in drains:
    best = None
    for _ in range(2):
        ing = make(IngestSettings(site="bench"))
        src = [("127.0.0.1", 7700)] * d
        t_host = list(range(len(dg)))
        c0 = time.process_time()
        for a in range(0, len(dg), d):
            b = min(a + d, len(dg))
            ing.process(dg[a:b], t_host[a:b], src[: b - a])
        c = time.process_time() - c0
        n = sum(x.received for x in ing.trackers.counters())
        assert n == 2 * len(dg), n
        best = c / n if best is None else min(best, c / n)
    out[d] = best * 1e6
print(json.dumps(out))
"""


def in_process(root: Path, drains: list[int], *, units: int = 20, frames: int = 300) -> dict:
    """CPU µs per sample of `Ingest.process` of the tree at `root`, per drain size."""
    env = dict(os.environ, PYTHONPATH=str(root))
    p = subprocess.run(
        [sys.executable, "-c", INPROC, str(units), str(frames), json.dumps(drains)],
        cwd=root, env=env, capture_output=True, text=True, check=True, timeout=600,
    )  # fmt: skip
    return {int(k): v for k, v in json.loads(p.stdout).items()}


# --- senders ----------------------------------------------------------------------------------
SENDER = r"""
import random, socket, sys, time
port, n_sensors, seconds = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3])
prefix = sys.argv[4]
rng = random.Random(n_sensors)
vals = [",".join(f"{rng.uniform(-1, 1) * s:.3g}" for s in (1,) * 3 + (200,) * 3 + (40,) * 3)
        for _ in range(n_sensors)]
ids = [(f"{prefix}a", i) if i < 16 else (f"{prefix}b", i - 16) for i in range(n_sensors)]
n = int(min(400_000 / n_sensors, 200_000))
seq0 = 2**32 - 1000  # wraps early on
dgrams = []
for k in range(n):
    seq, t_us = (seq0 + k) % 2**32, 10_000_000 + k * 8333
    dgrams.append("\n".join(f"IMC1,{u},{s},{seq},{t_us},R,{vals[i]}"
                            for i, (u, s) in enumerate(ids)).encode())
assert max(map(len, dgrams)) <= 1472, max(map(len, dgrams))
sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
print("ready", flush=True)
sys.stdin.readline()
addr, sent, t0 = ("127.0.0.1", port), 0, time.perf_counter()
deadline = t0 + seconds
for d in dgrams:
    try:
        sock.sendto(d, addr)
    except OSError:  # ENOBUFS: the kernel is full, try the next one
        continue
    sent += 1
    if not sent & 1023 and time.perf_counter() > deadline:
        break
print(sent, sent * n_sensors, time.perf_counter() - t0, flush=True)
"""

# Units x 2 sensors x 120 Hz, one datagram per unit frame, sent in 1 ms bursts at real time.
PACED = r"""
import random, socket, sys, time
port, units, seconds, prefix = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3]), sys.argv[4]
rng = random.Random(units)
frames = int(seconds * 120)
due, dgrams = [], []
for k in range(frames):
    for u in range(units):
        lines = []
        for s in range(2):
            v = ",".join(f"{rng.uniform(-1, 1) * m:.6f}" for m in (1,) * 3 + (200,) * 3 + (40,) * 3)
            lines.append(f"IMC1,{prefix}{u:04d},{s},{k},{10**9 + u * 977 + k * 8333},R,{v}")
        dgrams.append("\n".join(lines).encode())
        due.append(k / 120 + u / (120 * units))
sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
print("ready", flush=True)
sys.stdin.readline()
addr, sent, i, t0 = ("127.0.0.1", port), 0, 0, time.perf_counter()
while i < len(dgrams):
    now = time.perf_counter() - t0
    while i < len(dgrams) and due[i] <= now:
        sock.sendto(dgrams[i], addr)
        sent += 1
        i += 1
    time.sleep(0.001)
print(sent, sent * 2, time.perf_counter() - t0, flush=True)
"""


def start(script: str, *args: str) -> subprocess.Popen:
    p = subprocess.Popen(
        [sys.executable, "-c", script, *args],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    assert p.stdout is not None and p.stdout.readline().strip() == "ready"
    return p


def go(sender: subprocess.Popen) -> tuple[int, int, float]:
    assert sender.stdin is not None and sender.stdout is not None
    sender.stdin.write("\n")
    sender.stdin.flush()
    dgrams, records, elapsed = sender.stdout.readline().split()
    sender.wait()
    return int(dgrams), int(records), float(elapsed)


BARE = r"""
import socket, sys, time
sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
sock.bind(("127.0.0.1", 0))
print(sock.getsockname()[1], flush=True)
records, first, last = 0, None, None
while True:
    try:
        data, addr = sock.recvfrom(65536)
    except TimeoutError:
        break
    if data == b"stop":
        break
    now = time.perf_counter()
    if first is None:
        first = now
        sock.settimeout(2.0)
    for line in data.split(b"\n"):
        fields = line.split(b",")
        records += 1
    last = now
print(records, last - first, flush=True)
"""


def bare_loop(n_sensors: int, seconds: float) -> dict:
    rx = subprocess.Popen([sys.executable, "-c", BARE], stdout=subprocess.PIPE, text=True)
    assert rx.stdout is not None
    port = int(rx.stdout.readline())
    sender = start(SENDER, str(port), str(n_sensors), str(seconds), "bare")
    _, sent, send_s = go(sender)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.sendto(b"stop", ("127.0.0.1", port))
    records, span = rx.stdout.readline().split()
    rx.wait()
    return {"sent": sent, "send_rate": sent / send_s, "out": int(records),
            "rate": int(records) / float(span)}  # fmt: skip


# --- a real ingest ----------------------------------------------------------------------------
class Counter:
    """Counts samples and bundles on ingest's data key; the hold time of each bundle."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.samples = self.streams = self.messages = 0
        self.first = self.last = 0.0
        self.hold_ms: list[float] = []
        self.health: IngestHealth | None = None

    def on_bundle(self, sample) -> None:
        now_ns = time.time_ns()
        payload = sample.payload.to_bytes()
        n, newest, k = 0, 0, 0
        for s in iter_raw(payload):
            n += s.n
            k += 1
            if s.n:  # t_host_ns of the stream's last sample (field at its dtype offset)
                arr = np.frombuffer(s.records, dtype=s.kind.dtype, count=s.n)
                newest = max(newest, int(arr["t_host_ns"][-1]))
        now = time.perf_counter()
        with self.lock:
            if not self.samples:
                self.first = now
            self.samples += n
            self.streams += k
            self.messages += 1
            self.last = now
            self.hold_ms.append((now_ns - newest) / 1e6)

    def on_health(self, sample) -> None:
        self.health = from_bytes(IngestHealth, sample.payload.to_bytes())

    def reset(self) -> None:
        with self.lock:
            self.samples = self.streams = self.messages = 0
            self.hold_ms = []


def wait_quiet(counter: Counter, quiet_s: float = 1.0, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    last = -1
    while time.monotonic() < deadline:
        time.sleep(quiet_s)
        with counter.lock:
            n = counter.samples
        if n == last:
            return
        last = n


def cpu_s(pid: int) -> float:
    """utime + stime of a process, s (/proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class RealIngest:
    """A `kinestream ingest` of the tree at `root` publishing to `anchor`."""

    def __init__(self, root: Path, anchor: str, counter: Counter) -> None:
        self.port = free_port(socket.SOCK_DGRAM)
        self.counter = counter
        env = dict(
            os.environ, PYTHONPATH=str(root), KINESTREAM_ZENOH_CONNECT=anchor,
            KINESTREAM_ZENOH_LISTEN="tcp/127.0.0.1:0",
        )  # fmt: skip
        counter.health = None
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "ingest", "--host", "127.0.0.1", "--port",
             str(self.port), "--site", SITE, "--log-level", "ERROR"],
            cwd=root, env=env, stdout=subprocess.DEVNULL,
        )  # fmt: skip
        t0 = time.monotonic()
        while counter.health is None and time.monotonic() - t0 < 30:
            time.sleep(0.1)
        if counter.health is None:
            self.close()
            raise RuntimeError(f"ingest of {root} did not come up")

    def close(self) -> None:
        self.proc.send_signal(2)
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()

    def flat_out(self, n_sensors: int, seconds: float) -> dict:
        c = self.counter
        c.reset()
        sender = start(SENDER, str(self.port), str(n_sensors), str(seconds), f"s{n_sensors}")
        _, sent, send_s = go(sender)
        wait_quiet(c)
        with c.lock:
            n, msgs, span, streams = c.samples, c.messages, c.last - c.first, c.streams
        return {"sent": sent, "send_rate": sent / send_s, "out": n,
                "rate": n / span if span else 0.0, "per_bundle": n / max(msgs, 1),
                "per_stream": n / max(streams, 1)}  # fmt: skip

    def paced(self, units: int, seconds: float, prefix: str) -> dict:
        c = self.counter
        c.reset()
        sender = start(PACED, str(self.port), str(units), str(seconds), prefix)
        cpu0 = cpu_s(self.proc.pid)
        _, sent, _ = go(sender)
        wait_quiet(c, quiet_s=0.5)
        cpu = cpu_s(self.proc.pid) - cpu0
        with c.lock:
            n, msgs, hold = c.samples, c.messages, np.array(c.hold_ms)
        return {"sent": sent, "out": n, "cpu_us": cpu / max(n, 1) * 1e6,
                "per_bundle": n / max(msgs, 1),
                "hold_p50": float(np.percentile(hold, 50)) if len(hold) else np.nan,
                "hold_p99": float(np.percentile(hold, 99)) if len(hold) else np.nan}  # fmt: skip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=3.0, help="sending time per case, s")
    ap.add_argument("--sensors", default="1,2,17", help="records per datagram, flat out")
    ap.add_argument("--paced-units", type=int, default=20, help="units x 2 sensors x 120 Hz")
    ap.add_argument("--drains", default="1,5,12,60,512", help="datagrams per drain, in-process")
    ap.add_argument("--units", type=int, default=20, help="units x 2 sensors, in-process")
    ap.add_argument("--frames", type=int, default=300, help="frames per unit, in-process")
    ap.add_argument("--rounds", type=int, default=1, help="in-process rounds, trees alternating")
    ap.add_argument("--compare", type=Path, help="another tree's ingest, measured alongside")
    ap.add_argument("--skip-flat", action="store_true", help="no flat-out cases")
    ap.add_argument("--skip-paced", action="store_true", help="no real ingest process at all")
    args = ap.parse_args()
    cases = [int(x) for x in args.sensors.split(",")]
    drains = [int(x) for x in args.drains.split(",")]
    trees = {"this": ROOT}
    if args.compare is not None:
        trees = {"other": args.compare.resolve(), "this": ROOT}

    inproc: dict[str, dict[int, float]] = {name: {} for name in trees}
    for r in range(args.rounds):  # alternate which tree goes first: fair on a shared host
        for name, root in list(trees.items())[:: 1 if r % 2 == 0 else -1]:
            got = in_process(root, drains, units=args.units, frames=args.frames)
            for d, v in got.items():
                inproc[name][d] = min(v, inproc[name].get(d, v))
    names = list(trees)
    print(f"\nin-process: Ingest.process, CPU µs per sample ({args.units} units x 2 sensors, 1 "
          f"datagram per unit frame, best of {2 * args.rounds})")  # fmt: skip
    print(f"{'datagrams/drain':>15} | " + " | ".join(f"{n:>8}" for n in names)
          + (" | other/this" if len(names) == 2 else ""))  # fmt: skip
    for d in drains:
        row = [inproc[n][d] for n in names]
        ratio = f" | {row[0] / row[1]:>9.2f}x" if len(names) == 2 else ""
        print(f"{d:>15} | " + " | ".join(f"{v:>8.2f}" for v in row) + ratio)
    if args.skip_paced:
        return 0

    anchor = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    session = open_session(ZenohSettings(listen=[anchor], connect=[]))
    counter = Counter()
    session.declare_subscriber(keys.data_any(SITE, "raw"), counter.on_bundle)
    session.declare_subscriber(keys.health(SITE, "ingest", "0"), counter.on_health)
    paced: dict[str, dict] = {}
    flat: dict[str, list] = {}
    try:
        for name, root in trees.items():
            ing = RealIngest(root, anchor, counter)
            try:
                paced[name] = ing.paced(args.paced_units, args.seconds, f"p{name}")
                if not args.skip_flat:
                    flat[name] = [(n, bare_loop(n, args.seconds), ing.flat_out(n, args.seconds))
                                  for n in cases]  # fmt: skip
            finally:
                ing.close()
    finally:
        session.close()

    rate = args.paced_units * 2 * 120
    print(f"\npaced: a real ingest at {rate:,} samples/s ({args.paced_units} units x 2 x 120 Hz, "
          f"{args.seconds:g} s)")  # fmt: skip
    for n in names:
        p = paced[n]
        print(f"  {n:>5}: CPU {p['cpu_us']:6.2f} µs/sample, delivered {p['out']:,}/{p['sent']:,}, "
              f"{p['per_bundle']:.1f} samples/bundle, hold p50 {p['hold_p50']:.2f} ms "
              f"p99 {p['hold_p99']:.2f} ms")  # fmt: skip
    if len(names) == 2:
        ratio = paced["other"]["cpu_us"] / paced["this"]["cpu_us"]
        print(f"  CPU per sample, other/this: {ratio:.2f}x")
    for n in names if flat else []:
        print(f"\nflat out ({n}), UDP loopback -> Zenoh ({args.seconds:g} s per case)")
        cols = ["sensors/dgram", "sent rec/s", "bare loop rec/s", "delivered",
                "ingest samples/s", "delivered", "samples/bundle", "samples/stream",
                "ingest/bare"]  # fmt: skip
        head = " | ".join(f"{c:>{max(len(c), 9)}}" for c in cols)
        print(head)
        print("-" * len(head))
        for k, bare, ing in flat[n]:
            print(
                f"{k:>13} | {ing['send_rate']:>10,.0f} | {bare['rate']:>15,.0f} | "
                f"{bare['out'] / bare['sent']:>9.1%} | {ing['rate']:>16,.0f} | "
                f"{ing['out'] / ing['sent']:>9.1%} | {ing['per_bundle']:>14.1f} | "
                f"{ing['per_stream']:>14.1f} | {ing['rate'] / bare['rate']:>11.2f}"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
