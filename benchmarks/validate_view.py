"""Costs of the clinician-facing tools: Motive import, validation, report, live-view logging.

    python benchmarks/validate_view.py [--minutes 10] [--beds 10]

Every figure is a ratio against a baseline measured in the same run:

- Motive import of a `--minutes` take (two rigid bodies and 6 markers at 120 Hz) vs a bare
  `csv.reader` pass over the same text (the floor for any CSV importer in Python);
- validation of a simulated Table 4 session (reference angles, alignment, resampling, metrics)
  vs the session's own length (real time);
- report (PNG + HTML) vs the session's length;
- live view: rerun logging of segment and joint bundles (stick figure, transforms, scalars) to
  an .rrd file vs the decode of the same bundles alone, and the sustainable samples per second
  vs what `--beds` beds at 60 Hz (2 segments + 1 joint each) need.
"""

from __future__ import annotations

import argparse
import csv
import io
import sys
import tempfile
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._local import best_s
from schemas import bundles, keys
from schemas.batches import JOINT, SEGMENT
from schemas.bundles import BundleWriter
from schemas.quat import from_rotation
from services.simulator.core import simulate_session
from services.validate.core import validate_arrays
from services.validate.motive import MotiveTake, RigidBody, parse_motive


def motive_text(minutes: float) -> str:
    n = int(minutes * 60 * 120)
    rng = np.random.default_rng(0)
    cols = [np.arange(n)[:, None] / 120.0]
    types, names, quant, axes = [], [], [], []
    for rb in ("RB upper", "RB fore"):
        q = Rotation.random(n, random_state=1).as_quat()
        cols += [q, rng.normal(size=(n, 3)), rng.random((n, 1))]
        types += ["Rigid Body"] * 8
        names += [rb] * 8
        quant += ["Rotation"] * 4 + ["Position"] * 3 + ["Mean Marker Error"]
        axes += ["X", "Y", "Z", "W", "X", "Y", "Z", ""]
        for m in range(3):
            cols.append(rng.normal(size=(n, 3)))
            types += ["Rigid Body Marker"] * 3
            names += [f"{rb}:Marker{m}"] * 3
            quant += ["Position"] * 3
            axes += ["X", "Y", "Z"]
    data = np.concatenate(cols, axis=1)
    out = io.StringIO()
    out.write(
        "Format Version,1.21,Take Name,bench,Export Frame Rate,120.000000,Rotation Type,"
        "Quaternion,Length Units,Meters\n\n"
    )
    for row in (types, names, ["1"] * len(types), quant):
        out.write(",," + ",".join(row) + "\n")
    out.write("Frame,Time," + ",".join(axes) + "\n")
    fmt = "%d," + ",".join(["%.6f"] * data.shape[1]) + "\n"
    for i, row in enumerate(data.tolist()):
        out.write(fmt % (i, *row))
    return out.getvalue()


def bench_motive(minutes: float) -> None:
    text = motive_text(minutes)
    base = best_s(lambda: sum(1 for _ in csv.reader(io.StringIO(text))))
    t = best_s(lambda: parse_motive(text, source="bench"))
    rows = text.count("\n")
    print(f"Motive import, {minutes:g} min take ({rows} rows, {len(text) / 1e6:.1f} MB):")
    print(f"  csv.reader pass (baseline)  {base * 1e3:8.1f} ms")
    print(f"  parse_motive                {t * 1e3:8.1f} ms   = {t / base:.2f}x baseline, "
          f"{rows / t / 1e3:.0f} k rows/s")  # fmt: skip


def _sim_take(s) -> MotiveTake:
    tau = np.arange(0.0, s.t_s[-1] + 1.0, 1 / 120)
    ru, rf = s.model.segment_rotations(tau - 0.4)
    bodies = {
        n: RigidBody(n, "1", "", from_rotation(r), np.zeros((len(tau), 3)))
        for n, r in (("u:upper_arm", ru), ("u:forearm", rf))
    }
    return MotiveTake("b", "1.21", {}, 120.0, "Quaternion", "Global", np.arange(len(tau)), tau,
                      bodies)  # fmt: skip


def bench_validate_and_report() -> None:
    from services.report.core import ReportData, render_report

    s = simulate_session(seed=1)
    take = _sim_take(s)
    t_ns = 1_765_000_000_000_000_000 + np.round(s.t_s * 1e9).astype(np.int64)
    rng = np.random.default_rng(2)
    imu = {c: v + rng.normal(0, 1, s.n) for c, v in s.angles.items()}
    length = float(s.t_s[-1])
    t_val = best_s(lambda: validate_arrays(
        t_ns=t_ns, angles=imu, take=take, arm="u:upper_arm", forearm="u:forearm"))  # fmt: skip
    data = ReportData(t_ns=t_ns, angles=imu, bed="bed-1")
    t_rep = best_s(lambda: render_report(data), repeat=2)  # the two files' writes are noise
    print(f"Validation and report of a {length:.0f} s session ({s.n} samples at 60 Hz):")
    print(
        f"  validate_arrays             {t_val * 1e3:8.1f} ms   = {t_val / length:.4f}x real time"
    )
    print(
        f"  report PNG + HTML           {t_rep * 1e3:8.1f} ms   = {t_rep / length:.4f}x real time"
    )


def bench_view(beds: int) -> None:
    import rerun as rr

    from services.viewer.feed import process
    from services.viewer.scene import Scene

    s = simulate_session(seed=3, duration_s=30.0)
    t = 1_765_000_000_000_000_000 + np.round(s.t_s * 1e9).astype(np.int64)
    site = "bench"
    items = []
    # 100 ms batches, as fusion and kinematics publish them at 60 Hz: per pass one segment
    # bundle (both segments) and one joint bundle, on their data keys.
    for k in range(0, s.n, 6):
        sl = slice(k, k + 6)
        segs = BundleWriter()
        for seg in s.segments:
            arr = SEGMENT.empty(len(t[sl]))
            arr["t_ns"], arr["quat"] = t[sl], s.segment_quat[seg][sl]
            segs.add(SEGMENT, "bed-1", seg, arr)
        items.append((keys.data(site, "segment", "0"), segs.finish()))
        arr = JOINT.empty(len(t[sl]))
        arr["t_ns"] = t[sl]
        arr["angles"][:] = np.nan
        for i, v in enumerate(s.angles.values()):
            arr["angles"][:, i] = np.radians(v[sl])
        joints = BundleWriter()
        joints.add(JOINT, "bed-1", "right_elbow", arr)
        items.append((keys.data(site, "joint", "0"), joints.finish()))
    samples = sum(len(st.samples) for _, p in items for st in bundles.decode_streams(p))

    def decode_only() -> None:
        for _, p in items:
            bundles.decode_streams(p)

    def log_all(group: int) -> None:
        with tempfile.TemporaryDirectory() as d:
            rec = rr.RecordingStream("bench", send_properties=False)
            rec.set_sinks(rr.FileSink(str(Path(d) / "b.rrd")))
            scene = Scene(rec, single=True)
            for i in range(0, len(items), group):
                process(scene, items[i : i + group])
            rec.flush()
            rec.disconnect()

    base = best_s(decode_only)
    need = beds * 60 * 3
    print(
        f"Live view, {len(items)} bundles of 6-sample batches ({samples} samples, 30 s of one bed):"
    )
    print(f"  decode only (baseline)      {base * 1e3:8.1f} ms")
    for group, what in ((1, "one bundle at a time"), (30, "1 s backlog joined per key")):
        t_log = best_s(lambda g=group: log_all(g), repeat=2)
        rate = samples / t_log
        print(f"  rerun logging, {what:27s} {t_log * 1e3:7.1f} ms = {t_log / base:5.0f}x "
              f"baseline, {rate / 1e3:5.1f} k samples/s = {rate / need:4.1f}x what {beds} beds "
              "need")  # fmt: skip


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=10.0)
    p.add_argument("--beds", type=int, default=10)
    args = p.parse_args()
    bench_motive(args.minutes)
    bench_validate_and_report()
    bench_view(args.beds)
    return 0


if __name__ == "__main__":
    sys.exit(main())
