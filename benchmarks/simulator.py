"""Simulator throughput, as ratios against naive baselines measured in the same run.

    python benchmarks/simulator.py

1. synthesis: `simulate_session` (70 s at 120 Hz, both sensors) vs a per-frame scipy loop;
2. IMC1 text: `format_frames` records/s vs a bare f-string loop over the same values;
3. UDP: `send_datagrams` at `--speed max` (paced to 20k/s) and unpaced, vs a bare sendto loop
   on loopback (127.0.0.1 only).
"""

from __future__ import annotations

import socket
import sys
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script, too

from benchmarks._local import best_s
from services.simulator.core import format_frames, simulate_session
from services.simulator.sender import send_datagrams


def bench_synthesis() -> None:
    s = simulate_session(rate_hz=120.0, duration_s=70.0)
    t_vec = best_s(lambda: simulate_session(rate_hz=120.0, duration_s=70.0))
    n = s.n

    def naive(frames: int = 400) -> None:
        # Per-frame scipy objects: the cost the vectorised core avoids.
        model = s.model
        for t in s.t_s[:frames]:
            for h in (-1e-3, 0.0, 1e-3):
                ru, rf = model.segment_rotations(np.array([t + h]))
                model.positions(ru, rf)
            Rotation.from_rotvec([0.0, 0.0, 0.0]).apply([0.0, 0.0, 9.8])

    t_naive = best_s(naive, repeat=1) * n / 400
    print(
        f"synthesis: 70 s @120 Hz ({n} frames x 2 sensors) in {t_vec * 1e3:.1f} ms "
        f"= {2 * n / t_vec:,.0f} samples/s; per-frame loop {t_naive * 1e3:.0f} ms "
        f"(ratio {t_naive / t_vec:.0f}x)"
    )


def bench_wire() -> None:
    s = simulate_session(rate_hz=120.0, duration_s=70.0)
    t_fmt = best_s(lambda: format_frames(s, unit="imocap-sim00"))
    vals = np.concatenate([s.acc[0], s.gyr[0], s.mag[0]], axis=1).tolist()

    def bare() -> None:
        for _ in range(2):
            [f"IMC1,u,0,1,2,R,{','.join(f'{v:.6g}' for v in row)}" for row in vals]

    t_bare = best_s(bare)
    n = 2 * s.n
    print(
        f"IMC1 text: {n / t_fmt:,.0f} records/s; bare f-string loop {n / t_bare:,.0f} records/s "
        f"(ratio {t_bare / t_fmt:.2f}x)"
    )


def bench_udp() -> None:
    s = simulate_session(rate_hz=120.0, duration_s=20.0)
    w = format_frames(s, unit="imocap-sim00")
    payloads = [w.payload(d) for d in range(len(w.lines))] * 4
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    addr = rx.getsockname()
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    zero = np.zeros(len(payloads))

    def bare() -> None:
        for p in payloads:
            tx.sendto(p, addr)

    t_bare = best_s(bare)
    t_paced = best_s(lambda: send_datagrams(tx, addr, payloads, zero, speed=None), repeat=1)
    t_free = best_s(
        lambda: send_datagrams(tx, addr, payloads, zero, speed=None, max_rate=1e12), repeat=2
    )
    m = len(payloads)
    print(
        f"UDP: bare sendto {m / t_bare:,.0f} dgram/s; send_datagrams unpaced {m / t_free:,.0f} "
        f"dgram/s (ratio {t_bare / t_free:.2f}x); --speed max paced {m / t_paced:,.0f} dgram/s"
    )
    rx.close()
    tx.close()


if __name__ == "__main__":
    bench_synthesis()
    bench_wire()
    bench_udp()
