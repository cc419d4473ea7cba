"""BROAD real-data benchmark of the fusion service's filter path (docs/benchmarks.md).

    python benchmarks/fusion_broad.py [--data ../shared/data/broad] [--batch 57]
    python benchmarks/fusion_broad.py --offline [--data ../shared/data/broad]

For every trial (.mat) in the BROAD folder: the service's `FilterBank` (reorder buffer, sample
period derived from t_us, gap handling, VQF 9D with default parameters) is fed IMU batches of
`--batch` samples whose t_us are built from BROAD's 285.714 Hz; beside it, the reference row
is plain `vqf.VQF(1/fs).updateBatch(gyr, acc, mag)` on the same arrays. Printed per trial and
as the mean: BROAD's metric, RMSE in degrees over the `movement` samples (NaN truth rows
skipped) of the total, heading and inclination error of e = q_est ⊗ q_opt⁻¹. The service must
equal the reference within 0.05° (anything else is a unit, axis or timing bug); the script
exits 1 if it does not.

`--offline`: the same table for the reprocessing path (`kinestream reprocess`: the whole
`services.supervisor.reprocess.reprocess_bed` on the trial as one sensor's raw IMU records,
t_us from BROAD's rate, which is the unit's nominal rate) against plain
`vqf.offlineVQF(gyr, acc, mag, 1/fs)`; they must be equal bit for bit (exit 1 otherwise). The
last line compares the mean with online VQF's.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import scipy.io
import vqf

from schemas.batches import IMU
from schemas.quat import qconj, qmul
from services.fusion.filters import FilterBank

DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "broad"
TOLERANCE_DEG = 0.05


def broad_errors(q_est: np.ndarray, q_opt: np.ndarray, movement: np.ndarray) -> np.ndarray:
    """(total, heading, inclination) RMSE in degrees; q_* (N, 4) w x y z IMU -> ENU."""
    ok = movement & np.all(np.isfinite(q_opt), axis=1) & np.all(np.isfinite(q_est), axis=1)
    e = qmul(q_est[ok], qconj(q_opt[ok]))
    e = e / np.linalg.norm(e, axis=1, keepdims=True)
    w, z = np.abs(e[:, 0]), e[:, 3]
    total = 2 * np.arccos(np.clip(w, -1, 1))
    heading = 2 * np.arctan(np.abs(z / w))
    incl = 2 * np.arccos(np.clip(np.sqrt(w**2 + z**2), -1, 1))
    return np.degrees([np.sqrt(np.mean(x**2)) for x in (total, heading, incl)])


def load_trial(
    path: Path,
) -> tuple[float, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One BROAD .mat trial: rate (Hz), gyr (N, 3) rad/s, acc (N, 3) m/s², mag (N, 3),
    optical truth quaternions (N, 4) w x y z, movement mask (N,)."""
    d = scipy.io.loadmat(path)
    gyr, acc, mag = (
        np.ascontiguousarray(d[k], dtype=np.float64) for k in ("imu_gyr", "imu_acc", "imu_mag")
    )
    q_opt = np.asarray(d["opt_quat"], dtype=np.float64)
    movement = np.asarray(d["movement"]).ravel().astype(bool)
    return float(np.squeeze(d["sampling_rate"])), gyr, acc, mag, q_opt, movement


def service_path(
    gyr: np.ndarray, acc: np.ndarray, mag: np.ndarray, fs: float, *, batch: int
) -> tuple[np.ndarray, float]:
    """The service's filter bank on IMU batches with t_us from `fs`; returns (N, 4) quats
    (NaN where nothing came out) and the sample period it derived, s."""
    n = len(gyr)
    x = IMU.empty(n)
    x["t_us"] = 5_000_000 + np.rint(np.arange(n) * 1e6 / fs).astype(np.int64)
    x["t_host_ns"] = 1_700_000_000_000_000_000 + x["t_us"] * 1000
    x["seq"] = np.arange(n) % (1 << 32)
    x["acc"], x["gyr"], x["mag"] = acc, gyr, mag
    bank = FilterBank(mode9d=True)
    outs = []
    for k in range(0, n, batch):
        outs += bank.push("broad", 0, IMU, x[k : k + batch])
    outs += bank.flush("broad", 0)
    q = np.full((n, 4), np.nan)
    for o in outs:
        q[np.searchsorted(x["t_us"], o.t_us)] = o.quat
    period = bank.streams[("broad", 0)].filt.period_s
    return q, float(period)


def imu_records(gyr: np.ndarray, acc: np.ndarray, mag: np.ndarray, fs: float) -> np.ndarray:
    """A trial as one sensor's recorded IMU records: t_us from `fs`, host times 2 ms later."""
    n = len(gyr)
    x = IMU.empty(n)
    x["t_us"] = 5_000_000 + np.rint(np.arange(n) * 1e6 / fs).astype(np.int64)
    x["t_host_ns"] = 1_700_000_000_000_000_000 + x["t_us"] * 1000 + 2_000_000
    x["seq"] = np.arange(n) % (1 << 32)
    x["acc"], x["gyr"], x["mag"] = acc, gyr, mag
    return x


def reprocess_path(gyr: np.ndarray, acc: np.ndarray, mag: np.ndarray, fs: float) -> np.ndarray:
    """The reprocessing path on a trial: (N, 4) quats sensor -> ENU (NaN where none came out)."""
    from schemas.config import Bed, SensorAssignment
    from services.fusion.offline import OfflineParams
    from services.supervisor.reprocess import reprocess_bed

    x = imu_records(gyr, acc, mag, fs)
    bed = Bed(
        id="bed-1",
        patient="broad",
        sensors=[SensorAssignment(unit="broad", sensor=0, segment="right_forearm")],
    )
    rp = reprocess_bed(
        {("broad", 0): x}, bed, site="broad", params=OfflineParams(nominal_rates_hz=(fs,))
    )
    o = rp.orientations[("broad", 0)]
    q = np.full((len(x), 4), np.nan)
    q[np.searchsorted(x["t_us"], o["t_us"])] = o["quat"]
    return q


def main_offline(files: list[Path]) -> int:
    print(f"BROAD, {len(files)} trials; RMSE in degrees during movement (total/heading/incl.)")
    print(f"{'':<46} {'offlineVQF 9D':^20} {'reprocess path':^20} {'max':>10}")
    print(
        f"{'trial':<46} {'total':>6} {'head.':>6} {'incl.':>6} {'total':>6} {'head.':>6} "
        f"{'incl.':>6} {'|dq|':>10}"
    )
    ref_all, rep_all, on_all = [], [], []
    worst_dq = 0.0
    equal = True
    t_ref = t_rep = 0.0
    for f in files:
        fs, gyr, acc, mag, q_opt, movement = load_trial(f)
        t0 = time.perf_counter()
        q_ref = vqf.offlineVQF(gyr, acc, mag, 1.0 / fs)["quat9D"]
        t1 = time.perf_counter()
        q_rep = reprocess_path(gyr, acc, mag, fs)
        t2 = time.perf_counter()
        t_ref += t1 - t0
        t_rep += t2 - t1
        q_on = vqf.VQF(1.0 / fs).updateBatch(gyr, acc, mag)["quat9D"]
        equal = equal and bool(np.array_equal(q_ref, q_rep))
        dq = float(np.max(np.abs(q_ref - q_rep))) if np.isfinite(q_rep).all() else np.inf
        worst_dq = max(worst_dq, dq)
        er, es = broad_errors(q_ref, q_opt, movement), broad_errors(q_rep, q_opt, movement)
        ref_all.append(er)
        rep_all.append(es)
        on_all.append(broad_errors(q_on, q_opt, movement))
        print(
            f"{f.stem:<46} {er[0]:6.2f} {er[1]:6.2f} {er[2]:6.2f} {es[0]:6.2f} {es[1]:6.2f} "
            f"{es[2]:6.2f} {dq:10.1e}"
        )
    rm, sm, om = (np.mean(x, axis=0) for x in (ref_all, rep_all, on_all))
    print(
        f"{'mean':<46} {rm[0]:6.2f} {rm[1]:6.2f} {rm[2]:6.2f} {sm[0]:6.2f} {sm[1]:6.2f} "
        f"{sm[2]:6.2f} {worst_dq:10.1e}"
    )
    print(
        f"online VQF 9D on the same trials: mean total {om[0]:.2f}° (offline / online "
        f"{rm[0] / om[0]:.2f}); time: offlineVQF {t_ref:.2f} s, reprocess path {t_rep:.2f} s"
    )
    print(f"reprocess path vs offlineVQF: {'equal bit for bit' if equal else 'NOT EQUAL'}")
    return 0 if equal else 1


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--data", type=Path, default=DEFAULT_DATA, help="BROAD folder (.mat files)")
    p.add_argument("--batch", type=int, default=57, help="samples per batch (57 = 0.2 s)")
    p.add_argument(
        "--offline", action="store_true", help="the reprocessing path against offlineVQF"
    )
    a = p.parse_args()
    files = sorted(a.data.glob("*.mat"))
    if not files:
        print(f"no BROAD trials in {a.data}", file=sys.stderr)
        return 2
    if a.offline:
        return main_offline(files)
    print(f"BROAD, {len(files)} trials; RMSE in degrees during movement (total/heading/incl.)")
    print(f"{'':<46} {'reference VQF 9D':^20} {'service path':^20} {'max':>10}")
    print(
        f"{'trial':<46} {'total':>6} {'head.':>6} {'incl.':>6} {'total':>6} {'head.':>6} "
        f"{'incl.':>6} {'|diff|':>10}"
    )
    ref_all, svc_all = [], []
    t_ref = t_svc = 0.0
    for f in files:
        fs, gyr, acc, mag, q_opt, movement = load_trial(f)
        t0 = time.perf_counter()
        q_ref = vqf.VQF(1.0 / fs).updateBatch(gyr, acc, mag)["quat9D"]
        t1 = time.perf_counter()
        q_svc, period = service_path(gyr, acc, mag, fs, batch=a.batch)
        t2 = time.perf_counter()
        t_ref += t1 - t0
        t_svc += t2 - t1
        er, es = broad_errors(q_ref, q_opt, movement), broad_errors(q_svc, q_opt, movement)
        ref_all.append(er)
        svc_all.append(es)
        print(
            f"{f.stem:<46} {er[0]:6.2f} {er[1]:6.2f} {er[2]:6.2f} {es[0]:6.2f} {es[1]:6.2f} "
            f"{es[2]:6.2f} {np.max(np.abs(er - es)):10.4f}"
        )
    rm, sm = np.mean(ref_all, axis=0), np.mean(svc_all, axis=0)
    diff = float(np.max(np.abs(rm - sm)))
    worst = float(np.max(np.abs(np.array(ref_all) - np.array(svc_all))))
    print(
        f"{'mean':<46} {rm[0]:6.2f} {rm[1]:6.2f} {rm[2]:6.2f} {sm[0]:6.2f} {sm[1]:6.2f} "
        f"{sm[2]:6.2f} {diff:10.4f}"
    )
    print(
        f"sample period derived from t_us: {period * 1e6:.3f} µs (1/fs = {1e6 / fs:.3f} µs); "
        f"time: reference {t_ref:.2f} s, service path {t_svc:.2f} s ({t_ref / t_svc:.2f}x)"
    )
    ok = worst <= TOLERANCE_DEG
    print(
        f"service vs reference: worst trial difference {worst:.4f}° "
        f"({'within' if ok else 'OUTSIDE'} {TOLERANCE_DEG}°)"
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
