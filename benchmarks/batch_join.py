"""Batch helpers of `schemas.batches` against the plain way (same run).

    python benchmarks/batch_join.py [--repeat 200]

Rows: `concat` against `np.concatenate` for a backlog of 1,000 six-sample batches (fusion's
100 ms batch at 60 Hz), 10 batches of 100 and 2 of 5, SEGMENT (48 bytes) and IMU (92 bytes)
records; then, per six-sample payload, `peek` against `decode` and `encode_split` against
`encode` of each slice. The ratio column is the plain way's time / the helper's; both give
the same result (checked).
"""

from __future__ import annotations

import argparse
import sys
import timeit
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from schemas.batches import IMU, SEGMENT, concat, decode, encode, encode_split, peek


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeat", type=int, default=200)
    a = p.parse_args()
    rng = np.random.default_rng(0)
    print(f"{'kind':8} {'batches x samples':>18} {'concat µs':>10} {'np.concatenate µs':>18} ratio")
    for kind in (SEGMENT, IMU):
        for n, size in ((1000, 6), (10, 100), (2, 5)):
            parts = [kind.empty(size) for _ in range(n)]
            for x in parts:
                x.view(np.uint8)[:] = rng.integers(0, 256, x.nbytes, dtype=np.uint8)
            assert concat(kind, parts).tobytes() == np.concatenate(parts).tobytes()
            ours = timeit.timeit(lambda k=kind, p=parts: concat(k, p), number=a.repeat) / a.repeat
            base = timeit.timeit(lambda p=parts: np.concatenate(p), number=a.repeat) / a.repeat
            print(
                f"{kind.name:8} {f'{n} x {size}':>18} {ours * 1e6:10.1f} {base * 1e6:18.1f} "
                f"{base / ours:5.1f}"
            )
    x = SEGMENT.empty(600)
    ends = list(range(6, 601, 6))
    payloads = encode_split(SEGMENT, x, ends)
    assert payloads == [encode(SEGMENT, x[e - 6 : e]) for e in ends]
    n = a.repeat * len(ends)
    ours = timeit.timeit(lambda: [peek(p) for p in payloads], number=a.repeat) / n
    base = timeit.timeit(lambda: [decode(p) for p in payloads], number=a.repeat) / n
    print(f"peek / decode, per payload µs: {ours * 1e6:.2f} / {base * 1e6:.2f}  {base / ours:.1f}")
    ours = timeit.timeit(lambda: encode_split(SEGMENT, x, ends), number=a.repeat) / n
    base = timeit.timeit(lambda: [encode(SEGMENT, x[e - 6 : e]) for e in ends], number=a.repeat) / n
    print(f"encode_split / encode, per payload µs: {ours * 1e6:.2f} / {base * 1e6:.2f}", end="")
    print(f"  {base / ours:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
