"""Fusion's session clock: the cost of a refit and of `observe` over a full 60 s window.

    python benchmarks/fusion_clock.py [--baseline REV] [--units 250] [--seconds 120]
        [--refits 3000] [--repeat 5]

One unit's stream (60 Hz, 20 ms passes, 40 ppm drift, one-sided exponential network delay with
3 % WiFi stalls, seed 1) is fed through `SessionClock.observe_row` as fusion's passes do it
(`observe` with the arrays when the row says so, `newest_piece_issued` after each pass), and:

- `refit`: `_refit()` on the clock once its 60 buckets are full, `--refits` times from the same
  state (mapping pieces restored between calls), the median µs;
- `observe`: the whole stream per unit second (50 passes, about one refit), µs per unit second;
  x `--units` = the clock's CPU share of one core at that many units.

`--baseline REV` (default HEAD) also runs a `git worktree` of REV in the same run (child
processes alternate, best of `--repeat`), prints both and the ratio, and checks that both
trees issue the same session times and model parameters (a digest of every mapped time).
Issue 9's refit rewrite: `--baseline 949261e` (the numpy refit). Its share of fusion: divide
by fusion's CPU per second at the same units, e.g. `fusion_throughput.py --cpu --sensors ''
--clinic 500x120 --seconds 61` (250 units, the window full after 60 s): 60k / its samples/s.
"""

from __future__ import annotations

import argparse
import hashlib
import itertools
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PIECES = ("_p_start", "_p_ns", "_p_rate", "_l_start", "_l_ns", "_l_rate", "_c", "_s")


def child(seconds: float, refits: int) -> dict:
    import numpy as np

    from services.fusion.clock import SessionClock

    rng = np.random.default_rng(1)
    fs, pass_us = 60.0, 20_000
    n = int(seconds * fs)
    t_true = np.arange(n) / fs
    t_us = (7_000_000 + t_true * 1e6 * (1 + 40e-6)).astype(np.int64)
    delay = 400_000 + rng.exponential(4e6, n).astype(np.int64)
    stall = rng.random(n) < 0.03
    delay[stall] += (rng.random(int(stall.sum())) * 250e6).astype(np.int64)
    host = 1_700_000_000_000_000_000 + (t_true * 1e9).astype(np.int64) + delay
    y = host - t_us * 1000
    edges = np.searchsorted(t_us, np.arange(t_us[0], t_us[-1] + pass_us, pass_us))
    rows = []
    for a, b in itertools.pairwise(edges):
        if b > a:
            i = a + int(y[a:b].argmin())
            rows.append((a, b, int(t_us[a]), int(t_us[b - 1]), int(y[i]), int(t_us[i])))

    def feed(clock: SessionClock, rows: list, digest) -> None:
        for a, b, t0, t1, ymin, tym in rows:
            r = clock.observe_row(t0, t1, ymin, tym)
            if r is None or r == 1:
                clock.observe(t_us[a:b], host[a:b], jumped=None if r is None else False)
            p = clock.newest_piece_issued(t0, t1)
            if digest is not None:
                digest.update(clock.map(t_us[a:b], _issue=False).tobytes())
                digest.update(repr((p, clock._c, clock._s)).encode())

    d = hashlib.sha256()
    feed(SessionClock(), rows, d)
    t0 = time.process_time()
    feed(SessionClock(), rows, None)
    observe_us = (time.process_time() - t0) / (seconds - 1.0) * 1e6  # per unit second

    clock = SessionClock()
    feed(clock, rows, None)
    assert len(clock._buckets) == clock.window_buckets
    # Each refit from the same state (refits at one issued time would pile up pieces).
    state = [getattr(clock, k) for k in PIECES]
    times = []
    for _ in range(refits):
        for k, v in zip(PIECES, state, strict=True):
            setattr(clock, k, v)
        t0 = time.perf_counter()
        clock._refit()
        times.append(time.perf_counter() - t0)
    refit_us = statistics.median(times) * 1e6
    return {"refit_us": refit_us, "observe_us": observe_us, "digest": d.hexdigest()[:16]}


def run_tree(tree: Path, a: argparse.Namespace) -> dict:
    out = subprocess.run(
        [sys.executable, __file__, "--child", "--seconds", str(a.seconds), "--refits",
         str(a.refits)],
        cwd=tree, env={"PYTHONPATH": str(tree), "OPENBLAS_NUM_THREADS": "1", "PATH": "/usr/bin"},
        check=True, capture_output=True, text=True,
    )  # fmt: skip
    return json.loads(out.stdout)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--baseline", default="HEAD", help="git revision to compare ('' = none)")
    p.add_argument("--units", type=int, default=250)
    p.add_argument("--seconds", type=float, default=120.0, help="unit stream length, s")
    p.add_argument("--refits", type=int, default=3000)
    p.add_argument("--repeat", type=int, default=5)
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.child:
        print(json.dumps(child(a.seconds, a.refits)))
        return
    trees = {"this tree": ROOT}
    with tempfile.TemporaryDirectory() as tmp:
        if a.baseline:
            base = Path(tmp) / "base"
            subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(base),
                            a.baseline], check=True, capture_output=True)  # fmt: skip
            trees = {f"baseline {a.baseline}": base, **trees}
        try:
            best: dict[str, dict] = {}
            for _ in range(a.repeat):
                for name, tree in trees.items():
                    r = run_tree(tree, a)
                    b = best.setdefault(name, r)
                    for k in ("refit_us", "observe_us"):
                        b[k] = min(b[k], r[k])
                    assert r["digest"] == b["digest"]
        finally:
            if a.baseline:
                subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force",
                                str(base)], check=False)  # fmt: skip
    print(f"{'tree':<22} {'refit µs':>9} {'observe µs/unit-s':>18} "
          f"{'% core @' + str(a.units):>12}  digest")  # fmt: skip
    for name, r in best.items():
        share = r["observe_us"] * a.units / 1e6 * 100
        print(f"{name:<22} {r['refit_us']:9.1f} {r['observe_us']:18.1f} {share:11.2f}%  "
              f"{r['digest']}")  # fmt: skip
    if len(best) == 2:
        (b, n) = best.values()
        print(f"ratio this/baseline: refit {n['refit_us'] / b['refit_us']:.2f}, "
              f"observe {n['observe_us'] / b['observe_us']:.2f}; digests "
              f"{'equal' if b['digest'] == n['digest'] else 'DIFFER'}")  # fmt: skip


if __name__ == "__main__":
    main()
