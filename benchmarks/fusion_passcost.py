"""Fusion's cost per (sensor, pass): instructions (cachegrind), a profile, and an output digest.

    python benchmarks/fusion_passcost.py make --sensors 1000 --per-pass 4 --out /tmp/l.pkl
        [--fs HZ --pass-ms 20 --drains 1 --warmup 0.5 --seconds 0.3 --loss 0]
    python benchmarks/fusion_passcost.py run --load /tmp/l.pkl --passes 12 [--digest]
    python benchmarks/fusion_passcost.py profile --load /tmp/l.pkl [--sort tottime]
    python benchmarks/fusion_passcost.py instr --load /tmp/l.pkl [--python PY] [--tree DIR]
    python benchmarks/fusion_passcost.py vqf [--samples 1,4,8,16]

`make`: one load of `fusion_throughput.make_load` (sensors x per-pass samples per pass of
`--pass-ms`, i.e. fs = per-pass / pass length, or `--fs`; each pass in `--drains` ingest
bundles; seed 1), pickled, so that every run and every tree
meets the same bytes. `run`: the load through `FusionEngine` as `fusion_throughput.run_service`
does it (`tune_gc`, `handle_bundle`, `tick`, the two bundles of each `drain_batches` pass), the
warm-up passes and then `--passes` more; `--digest` prints the SHA-256 of every published
bundle (orientation and segment) in order, to show a change bit-identical on a big load.
`profile`: cProfile of the timed passes. `instr`: `run` twice under valgrind
(`--tool=cachegrind --cache-sim=no`, `OPENBLAS_NUM_THREADS=1`), with 2 and 12 passes after the
warm-up; the difference over 10 passes x the sensors is the instructions per (sensor, pass),
load-independent (VQF and the output bundles included). `--tree DIR` runs another tree's
services (`PYTHONPATH=DIR`, e.g. from `git archive`) with this load. `vqf`: instructions of
one `vqf.VQF.updateBatch` call (9D) of k samples and the four `tobytes` of its outputs that a
pass makes, by the same difference (2,000 calls against none), for each `--samples` k.
"""

from __future__ import annotations

import argparse
import cProfile
import hashlib
import os
import pickle
import pstats
import re
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))  # fusion_throughput (the services come from the path)

import fusion_throughput as ft  # noqa: E402


def make(a: argparse.Namespace) -> None:
    ft.PASS_S = a.pass_ms * 1e-3
    fs = a.fs or a.per_pass / ft.PASS_S
    name = f"{a.sensors} x {fs * ft.PASS_S:g}/pass" + (
        f" in {a.drains} bundles" if a.drains > 1 else ""
    )
    load = ft.make_load(
        name,
        a.sensors,
        fs,
        a.seconds,
        warmup=a.warmup,
        drains=a.drains,
        loss=a.loss,
        seed=1,
    )
    load.arrays = []  # the bare-VQF baseline's arrays: not needed here
    load.pass_s = ft.PASS_S  # type: ignore[attr-defined]
    with open(a.out, "wb") as f:
        pickle.dump(load, f, protocol=pickle.HIGHEST_PROTOCOL)
    print(f"{a.out}: {load.name}, {load.passes} passes ({load.warm} warm-up)")


def run(load: ft.Load, passes: int, *, digest: bool = False, prof: cProfile.Profile | None = None):
    from runtime.service import tune_gc
    from schemas.config import parse_clinic_config
    from services.fusion.engine import BatchesOut, FusionEngine
    from services.fusion.settings import FusionSettings

    ft.PASS_S = getattr(load, "pass_s", ft.PASS_S)  # pass_end_ns: the load's pass length
    eng = FusionEngine(
        parse_clinic_config(ft.config(load.sensors)),
        FusionSettings(site=ft.SITE, auto_calibrate=False),
    )
    tune_gc()
    h = hashlib.sha256()
    handle = eng.handle_bundle
    end = min(load.passes, load.warm + passes)
    if end - load.warm < passes:
        raise SystemExit(f"the load has {load.passes - load.warm} passes after its warm-up")
    for p in range(end):
        if prof is not None and p == load.warm:
            prof.enable()
        now = ft.pass_end_ns(p)
        for payload in load.msgs[p]:
            handle(payload, now_ns=now)
        eng.tick(now)
        for o in eng.drain_batches():
            if isinstance(o, BatchesOut):
                ori, seg = o.bundles()
                if digest:
                    h.update(ori)
                    h.update(seg)
    if prof is not None:
        prof.disable()
    return eng, h.hexdigest()


def _load(path: str) -> ft.Load:
    with open(path, "rb") as f:
        return pickle.load(f)


def instructions(cmd: list[str], env: dict[str, str]) -> int:
    with tempfile.NamedTemporaryFile(suffix=".cg") as out:
        subprocess.run(
            [
                "valgrind",
                "--tool=cachegrind",
                "--cache-sim=no",
                f"--cachegrind-out-file={out.name}",
                *cmd,
            ],
            env=env,
            check=True,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        text = Path(out.name).read_text()
    m = re.search(r"^summary:\s+(\d+)", text, re.M)
    assert m is not None
    return int(m.group(1))


_VQF_CALLS = """
import sys, numpy as np, vqf
calls, k = int(sys.argv[1]), int(sys.argv[2])
f, rng = vqf.VQF(1 / 120), np.random.default_rng(1)
gyr = np.ascontiguousarray(0.1 * rng.standard_normal((k, 3)))
acc = np.ascontiguousarray([0.0, 0.0, 9.81] + 0.02 * rng.standard_normal((k, 3)))
mag = np.ascontiguousarray([0.0, 25.0, -40.0] + 0.3 * rng.standard_normal((k, 3)))
for _ in range(calls):
    o = f.updateBatch(gyr, acc, mag)
    o["quat9D"].tobytes(), o["magDistDetected"].tobytes(), o["bias"].tobytes()
    o["restDetected"].tobytes()
"""


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    m = sub.add_parser("make")
    m.add_argument("--sensors", type=int, default=1000)
    m.add_argument("--per-pass", type=int, default=4, help="samples per sensor and pass")
    m.add_argument("--fs", type=float, help="or the sampling rate, Hz (per-pass follows)")
    m.add_argument("--pass-ms", type=float, default=20.0, help="pass length, ms")
    m.add_argument("--drains", type=int, default=1, help="ingest bundles per pass")
    m.add_argument("--warmup", type=float, default=0.5, help="s")
    m.add_argument("--seconds", type=float, default=0.3, help="after the warm-up")
    m.add_argument("--loss", type=float, default=0.0)
    m.add_argument("--out", required=True)
    r = sub.add_parser("run")
    r.add_argument("--load", required=True)
    r.add_argument("--passes", type=int, default=12)
    r.add_argument("--digest", action="store_true")
    pr = sub.add_parser("profile")
    pr.add_argument("--load", required=True)
    pr.add_argument("--passes", type=int, default=12)
    pr.add_argument("--sort", default="tottime")
    pr.add_argument("--lines", type=int, default=40)
    ins = sub.add_parser("instr")
    ins.add_argument("--load", required=True)
    ins.add_argument("--python", default=sys.executable)
    ins.add_argument("--tree", help="another tree's services (PYTHONPATH)")
    vq = sub.add_parser("vqf")
    vq.add_argument("--samples", default="1,4,8,16")
    vq.add_argument("--python", default=sys.executable)
    a = p.parse_args()
    if a.cmd == "make":
        make(a)
    elif a.cmd == "run":
        eng, d = run(_load(a.load), a.passes, digest=a.digest)
        print(f"samples out {eng.samples_out}" + (f" sha256 {d}" if a.digest else ""))
    elif a.cmd == "profile":
        prof = cProfile.Profile()
        run(_load(a.load), a.passes, prof=prof)
        pstats.Stats(prof).sort_stats(a.sort).print_stats(a.lines)
    elif a.cmd == "vqf":
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
        for k in [int(v) for v in a.samples.split(",")]:
            base = [a.python, "-c", _VQF_CALLS]
            i0 = instructions([*base, "0", str(k)], env)
            i1 = instructions([*base, "2000", str(k)], env)
            print(f"updateBatch of {k} samples: {(i1 - i0) / 2000 / 1e3:.1f}k instructions")
    else:
        load = _load(a.load)
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
        if a.tree:
            env["PYTHONPATH"] = a.tree
        base = [a.python, str(Path(__file__).resolve()), "run", "--load", a.load, "--passes"]
        i2 = instructions([*base, "2"], env)
        i12 = instructions([*base, "12"], env)
        per = (i12 - i2) / (10 * load.sensors)
        print(f"{load.name}: {per / 1e3:.1f}k instructions per (sensor, pass)")


if __name__ == "__main__":
    main()
