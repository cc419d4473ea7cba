"""Ingest throughput: samples/s from UDP into Zenoh at 1, 2 and 17 sensors per datagram.

    python benchmarks/ingest.py [--seconds 3] [--sensors 1,2,17]

A sender subprocess blasts pre-built IMC1 kind-R datagrams (distinct seq per sensor, values
with 3-4 significant digits so that 17 records fit in 1472 bytes; 17 sensors = one unit's
16 + another unit's first) over loopback for `--seconds` at most. Two receivers, one after the
other, in the same run:

- baseline: a bare Python loop in a subprocess, `recvfrom` + `split` into records and fields
  (no validation, no conversion, no publishing);
- ingest: a real `kinestream ingest` process publishing to Zenoh (one bundle per drain on
  `keys.data(site, "raw", instance)`), and a counting subscriber here (it walks each bundle's
  stream headers, `schemas.bundles.iter_raw`).

Rates are counted between the first and last record received. The sender runs flat out, so
whatever a receiver cannot keep up with is dropped by the kernel; "delivered" is the share of
sent records that came out. Target: >= 100k samples/s published by one ingest process. The
machine's cores are shared by sender, receiver and subscriber, so figures are lower bounds.
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import threading
import time

from _local import ROOT, free_port

sys.path.insert(0, str(ROOT))

from schemas import keys
from schemas.bundles import iter_raw
from schemas.messages import IngestHealth, from_bytes
from schemas.transport import ZenohSettings, open_session

SITE = "bench"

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


def start_sender(port: int, n_sensors: int, seconds: float, prefix: str) -> subprocess.Popen:
    p = subprocess.Popen(
        [sys.executable, "-c", SENDER, str(port), str(n_sensors), str(seconds), prefix],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert p.stdout is not None and p.stdout.readline().strip() == "ready"
    return p


def go(sender: subprocess.Popen) -> tuple[int, int, float]:
    assert sender.stdin is not None and sender.stdout is not None
    sender.stdin.write("\n")
    sender.stdin.flush()
    dgrams, records, elapsed = sender.stdout.readline().split()
    sender.wait()
    return int(dgrams), int(records), float(elapsed)


def bare_loop(n_sensors: int, seconds: float) -> dict:
    rx = subprocess.Popen([sys.executable, "-c", BARE], stdout=subprocess.PIPE, text=True)
    assert rx.stdout is not None
    port = int(rx.stdout.readline())
    sender = start_sender(port, n_sensors, seconds, "bare")
    _, sent, send_s = go(sender)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.sendto(b"stop", ("127.0.0.1", port))
    records, span = rx.stdout.readline().split()
    rx.wait()
    return {"sent": sent, "send_rate": sent / send_s, "out": int(records),
            "rate": int(records) / float(span)}  # fmt: skip


class Counter:
    """Counts samples, streams (a sensor's batch in a bundle) and messages (bundles) of
    ingest's data key."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.samples = self.streams = self.messages = 0
        self.first = self.last = 0.0
        self.health: IngestHealth | None = None

    def on_bundle(self, sample) -> None:
        ns = [s.n for s in iter_raw(sample.payload.to_bytes())]
        now = time.perf_counter()
        with self.lock:
            if not self.samples:
                self.first = now
            self.samples += sum(ns)
            self.streams += len(ns)
            self.messages += 1
            self.last = now

    def on_health(self, sample) -> None:
        self.health = from_bytes(IngestHealth, sample.payload.to_bytes())

    def reset(self) -> None:
        with self.lock:
            self.samples = self.streams = self.messages = 0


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


def through_ingest(counter: Counter, port: int, n_sensors: int, seconds: float) -> dict:
    counter.reset()
    sender = start_sender(port, n_sensors, seconds, f"s{n_sensors}")
    _, sent, send_s = go(sender)
    wait_quiet(counter)
    with counter.lock:
        n, msgs, span = counter.samples, counter.messages, counter.last - counter.first
        streams = counter.streams
    return {"sent": sent, "send_rate": sent / send_s, "out": n, "rate": n / span if span else 0.0,
            "per_batch": n / max(streams, 1), "per_msg": n / max(msgs, 1)}  # fmt: skip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=3.0, help="sending time per case, s")
    ap.add_argument("--sensors", default="1,2,17", help="sensors (records) per datagram")
    args = ap.parse_args()
    cases = [int(x) for x in args.sensors.split(",")]

    anchor_port = free_port(socket.SOCK_STREAM)
    anchor = f"tcp/127.0.0.1:{anchor_port}"
    udp_port = free_port(socket.SOCK_DGRAM)
    session = open_session(ZenohSettings(listen=[anchor], connect=[]))
    counter = Counter()
    session.declare_subscriber(keys.data(SITE, "raw", "0"), counter.on_bundle)
    session.declare_subscriber(keys.health(SITE, "ingest", "0"), counter.on_health)
    env = dict(
        os.environ, KINESTREAM_ZENOH_CONNECT=anchor, KINESTREAM_ZENOH_LISTEN="tcp/127.0.0.1:0"
    )
    ingest = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "ingest", "--host", "127.0.0.1", "--port",
         str(udp_port), "--site", SITE, "--log-level", "WARNING"],
        cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        t0 = time.monotonic()
        while counter.health is None and time.monotonic() - t0 < 30:
            time.sleep(0.1)
        if counter.health is None:
            print("ingest did not come up", file=sys.stderr)
            return 1
        rows = []
        for n in cases:
            bare = bare_loop(n, args.seconds)
            ing = through_ingest(counter, udp_port, n, args.seconds)
            rows.append((n, bare, ing))
    finally:
        ingest.send_signal(2)
        ingest.wait(timeout=10)
        session.close()

    print(
        f"\ningest throughput, UDP loopback -> Zenoh ({args.seconds:g} s per case, sender flat out)"
    )
    cols = ["sensors/dgram", "sent rec/s", "bare loop rec/s", "delivered", "ingest samples/s",
            "delivered", "samples/batch", "samples/msg", "ingest/bare"]  # fmt: skip
    head = " | ".join(f"{c:>{max(len(c), 9)}}" for c in cols)
    print(head)
    print("-" * len(head))
    for n, bare, ing in rows:
        print(
            f"{n:>13} | {ing['send_rate']:>10,.0f} | {bare['rate']:>15,.0f} | "
            f"{bare['out'] / bare['sent']:>9.1%} | {ing['rate']:>16,.0f} | "
            f"{ing['out'] / ing['sent']:>9.1%} | {ing['per_batch']:>13.1f} | "
            f"{ing['per_msg']:>11.1f} | {ing['rate'] / bare['rate']:>11.2f}"
        )
    best = max(r[2]["rate"] for r in rows)
    print(f"\ntarget >= 100,000 samples/s published by one ingest: best {best:,.0f} "
          f"({'met' if best >= 100_000 else 'NOT met'})")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
