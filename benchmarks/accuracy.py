"""Joint-angle accuracy on simulated Table 4 sessions: static-only vs functional calibration.

    python benchmarks/accuracy.py [--rate 60] [--seeds 0,1,2,3] [--misalign 0,3,6] [--arm right]

For each mounting misalignment (deg, random axis per seed) the simulator's session goes
1. "ideal": the simulator's true sensor orientations (a perfect filter), the static calibration
   of fusion (paper eq. 10: every segment frame = the reference forearm's nominal frame with
   its tilt removed, in the calibration pose), then kinematics; and
2. "fusion": the raw IMU samples through fusion's own engine (`services.fusion.engine`: session
   clock, VQF 9D, auto static calibration on the first still window, segment orientations),
   then kinematics' pipeline (alignment, angles, the live functional calibration).
RMSE (deg) against the simulator's truth for elbow flexion and forearm pronation, over every
sample after the static calibration, for the static frames alone ("static"), with the
functional calibration estimated from the whole session and applied to all of it, offline
("functional"), and, for the fusion path, what the live pipeline published ("live": static
frames until its functional estimate is accepted, after the second flexion, the estimate from
then on, refined as repetitions come in). The paper's figures against optical capture were
3.82° (flexion) and 3.46° (pronation). The baseline row of each block is the static-only
method, so the ratio column is functional / static (live / static).

The functions are also the regression test's (tests/unit/test_accuracy.py).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from schemas.batches import FLAG_CALIBRATED, IMU
from schemas.bundles import BundleWriter
from schemas.config import Bed, ClinicConfig, SensorAssignment
from schemas.joints import JOINTS
from schemas.messages import Calibration
from schemas.quat import from_rotation, to_rotation
from services.kinematics.align import JointAligner
from services.kinematics.angles import (
    euler,
    joint_frame_quat,
    motions_from_euler,
    relative_quat,
)
from services.kinematics.functional import FunctionalResult, estimate_elbow
from services.kinematics.pipeline import BedKinematics
from services.simulator.core import SimSession, simulate_session

ELBOW = JOINTS["elbow"]
T0_NS = 1_700_000_000_000_000_000  # host clock at the simulated session start
LATENCY_NS = 2_000_000  # one-way network delay (the session clock's lower envelope)
UNIT = "imocap-sim00"  # the simulated unit


@dataclass
class Result:
    """RMSE (deg) of flexion and pronation, static-only and functional, plus the estimate."""

    static: tuple[float, float]
    functional: tuple[float, float]
    estimate: FunctionalResult
    samples: int
    live_accepted: bool = False  # the pipeline's own live estimate was accepted
    live: tuple[float, float] = (np.nan, np.nan)  # RMSE of what the live pipeline published
    live_counts: dict[str, int] = field(default_factory=dict)  # its repetitions per exercise
    live_accepted_s: float = np.nan  # session time (true s) the live estimate was first applied


def _rms(a: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(a))))


def truth_at(s: SimSession, t_true_s: np.ndarray) -> np.ndarray:
    """(M, 2) truth flexion, pronation (deg) at true times (M,) s."""
    f = np.interp(t_true_s, s.t_s, s.angles[f"{s.arm}_elbow_flexion_deg"])
    p = np.interp(t_true_s, s.t_s, s.angles[f"{s.arm}_forearm_pronation_deg"])
    return np.column_stack([f, p])


def evaluate(s: SimSession, t_true_s: np.ndarray, q_rel: np.ndarray) -> Result:
    """Static-only vs functional RMSE of the elbow from R_rel (M, 4) at true times (M,) s."""
    q = joint_frame_quat(s.arm, q_rel)
    truth = truth_at(s, t_true_s)
    static = motions_from_euler(ELBOW, euler(ELBOW, q))[:, :2]
    est = estimate_elbow((t_true_s * 1e9).astype(np.int64), q)
    func = static
    if est.ok:
        kp, kd = est.correction
        func = motions_from_euler(
            ELBOW, euler(ELBOW, joint_frame_quat("right", q, correction=(kp, kd)))
        )[:, :2]
    err_s = np.rad2deg(static) - truth
    err_f = np.rad2deg(func) - truth
    return Result(
        static=(_rms(err_s[:, 0]), _rms(err_s[:, 1])),
        functional=(_rms(err_f[:, 0]), _rms(err_f[:, 1])),
        estimate=est,
        samples=len(t_true_s),
    )


# --- 1. ideal orientations + fusion's static calibration --------------------------------------
def ideal(s: SimSession, *, window_s: tuple[float, float] = (2.5, 4.5)) -> Result:
    """Perfect sensor orientations; static calibration as fusion does it (module docstring)."""
    sens = [to_rotation(s.sensor_quat[i]) for i in range(2)]
    nominal = Rotation.from_euler("XYZ", s.mount_nominal_deg, degrees=True)
    w = (s.t_s >= window_s[0]) & (s.t_s <= window_s[1])
    mean = [sens[i][w].mean() for i in range(2)]
    # Body frame: the forearm's nominal segment frame, its Y axis turned onto the vertical.
    ref = mean[1] * nominal[1].inv()
    y = ref.apply([0.0, 1.0, 0.0])
    axis = np.cross(y, [0.0, 0.0, 1.0])
    sin = np.linalg.norm(axis)  # 0 when the nominal frame is upright already
    g = Rotation.from_rotvec(axis / max(sin, 1e-300) * np.arctan2(sin, y[2]))
    body = g * ref
    mounts = [body.inv() * mean[i] for i in range(2)]  # R_AS: segment = body at calibration
    seg = [sens[i] * mounts[i].inv() for i in range(2)]
    after = s.t_s > window_s[1]
    q_rel = from_rotation(seg[0][after].inv() * seg[1][after])
    return evaluate(s, s.t_s[after], q_rel)


# --- 2. raw samples through fusion's engine, then kinematics' pipeline -------------------------
def imu_batches(s: SimSession, i: int, *, batch: int, rng: np.random.Generator) -> list[np.ndarray]:
    x = IMU.empty(s.n)
    x["t_us"] = s.t_us
    jitter = rng.integers(0, 1_000_000, s.n)  # 0-1 ms of extra delay
    x["t_host_ns"] = T0_NS + (s.t_s * 1e9).astype(np.int64) + LATENCY_NS + jitter
    x["seq"] = np.arange(s.n)
    x["acc"], x["gyr"], x["mag"] = s.acc[i], s.gyr[i], s.mag[i]
    return [x[k : k + batch] for k in range(0, s.n, batch)]


def sim_bed(s: SimSession, *, heading: str = "magnetometer") -> Bed:
    """The simulated unit's bed: sensor i on the session's segment i at its nominal mount."""
    return Bed(
        id="bed-1",
        patient="p-001",
        heading=heading,
        sensors=[
            SensorAssignment(
                unit=UNIT, sensor=i, segment=s.segments[i], mount_deg=tuple(s.mount_nominal_deg[i])
            )
            for i in range(2)
        ],
    )


def sim_fusion(s: SimSession, *, heading: str = "magnetometer"):
    """Fusion's engine for `sim_bed` (site "bench")."""
    from services.fusion.engine import FusionEngine
    from services.fusion.settings import FusionSettings

    config = ClinicConfig(site="bench", beds=[sim_bed(s, heading=heading)])
    return FusionEngine(config, FusionSettings(site="bench"))


def fused(fusion, feeds: list[list[np.ndarray]]) -> Iterator[tuple[int, list]]:
    """The two sensors' batches (`imu_batches`) through `fusion` drain by drain: per drain
    (host ns now, its outputs one per sensor); the caller takes them before the next."""
    from services.fusion.engine import expand

    for k in range(len(feeds[0])):
        now = int(max(feeds[i][k]["t_host_ns"].max() for i in range(2)))
        w = BundleWriter()  # both sensors of a drain in one bundle, as ingest publishes them
        for i in range(2):
            w.add(IMU, UNIT, str(i), feeds[i][k])
        fusion.handle_bundle(w.finish(), now_ns=now)
        fusion.tick(now)
        yield now, expand(fusion.drain_batches())


def fusion_to_kinematics(
    s: SimSession, fusion, feeds: list[list[np.ndarray]], live: BedKinematics, aligner=None
) -> Iterator[tuple[int, Calibration | None, list[np.ndarray]]]:
    """`fused` into the live pipeline (everything, as the service does; fusion's first accepted
    static calibration applied) and, from that calibration on, the calibrated segments into
    `aligner` (a `JointAligner`, if given): per drain (host ns now, the static calibration or
    None, the joint batches `live` published); the caller takes them before the next."""
    from services.fusion.engine import CalibrationOut, SegmentOut

    static: Calibration | None = None
    for now, outs in fused(fusion, feeds):
        for out in outs:
            if isinstance(out, CalibrationOut) and out.msg.ok and static is None:
                live.on_calibration(out.msg)
                static = out.msg  # from when segments are calibrated
            elif isinstance(out, SegmentOut):
                live.push(out.segment, out.data, now_ns=now)
                if aligner is None or static is None:
                    continue
                if np.all(out.data["flags"] & FLAG_CALIBRATED):
                    first = out.segment == s.segments[0]
                    push = aligner.push_proximal if first else aligner.push_distal
                    push(out.data["t_ns"], out.data["quat"], now_ns=now)
        yield now, static, [x for _, x in live.process(now_ns=now)]


def through_fusion(s: SimSession, *, batch: int = 6, seed: int = 0) -> Result:
    """Raw IMU -> fusion engine -> segment batches -> kinematics (see the module docstring).

    The static-only and offline functional figures come from the calibrated segment batches
    aligned by `JointAligner` (as the pipeline does); the live pipeline (`BedKinematics`, with
    its own functional estimate applied once accepted, attempted as the engine does) runs
    alongside for `live`, `live_accepted`, `live_accepted_s` and `live_counts`.
    """
    live = BedKinematics(site="bench", bed="bed-1")
    aligner = JointAligner()
    rng = np.random.default_rng(seed)
    feeds = [imu_batches(s, i, batch=batch, rng=rng) for i in range(2)]
    static: Calibration | None = None
    published: list[np.ndarray] = []
    accepted_ns: int | None = None
    # `static` after the loop: the static calibration the session ended with.
    for now, static, joints in fusion_to_kinematics(s, sim_fusion(s), feeds, live, aligner):  # noqa: B007
        published += joints
        # As the engine does: when a repetition completed.
        if live.try_functional(news_only=True) and accepted_ns is None:
            accepted_ns = now
    published += [x for _, x in live.process(now_ns=0, flush=True)]
    if static is None:
        raise RuntimeError("fusion never calibrated the simulated session")
    cal_end = static.t_ns
    a = aligner.pull(flush=True)
    t_true = (a.t_ns - T0_NS - LATENCY_NS) * 1e-9
    res = evaluate(s, t_true, relative_quat(a.q_prox, a.q_dist))
    res.live_accepted = any(js.result is not None for js in live.joints.values())
    j = np.concatenate(published)
    j = j[j["t_ns"] > cal_end]
    err = np.rad2deg(j["angles"][:, :2]) - truth_at(s, (j["t_ns"] - T0_NS - LATENCY_NS) * 1e-9)
    res.live = (_rms(err[:, 0]), _rms(err[:, 1]))
    if accepted_ns is not None:
        res.live_accepted_s = (accepted_ns - T0_NS - LATENCY_NS) * 1e-9
    for an in live.analytics():
        for m in an.motions:
            res.live_counts.update(m.counts)
    return res


def session(*, misalign: float, seed: int, rate: float = 60.0, arm: str = "right") -> SimSession:
    """The simulator's Table 4 session with the given misalignment (deg) and seed."""
    return simulate_session(arm=arm, rate_hz=rate, seed=seed, misalign_deg=misalign)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rate", type=float, default=60.0)
    p.add_argument("--seeds", default="0,1,2,3")
    p.add_argument("--misalign", default="0,3,6")
    p.add_argument("--arm", default="right")
    a = p.parse_args()
    seeds = [int(x) for x in a.seeds.split(",")]
    print(f"elbow RMSE vs simulator truth, deg ({a.arm} arm, {a.rate:g} Hz, seeds {a.seeds});")
    print("paper (Imocap vs optical capture): flexion 3.82, pronation 3.46")
    head = ("path", "misalign", "method", "flexion", "pronation", "ratio f/p")
    print(f"{head[0]:7} {head[1]:>8} {head[2]:11} {head[3]:>8} {head[4]:>9} {head[5]:>10}")
    for path, fn in (("ideal", ideal), ("fusion", through_fusion)):
        for mis in (float(x) for x in a.misalign.split(",")):
            rs = [fn(session(misalign=mis, seed=k, rate=a.rate, arm=a.arm)) for k in seeds]
            st = np.mean([r.static for r in rs], axis=0)
            fu = np.mean([r.functional for r in rs], axis=0)
            ok = sum(r.estimate.ok for r in rs)
            lv = np.mean([r.live for r in rs], axis=0)
            print(f"{path:7} {mis:8.1f} {'static':11} {st[0]:8.2f} {st[1]:9.2f} {'1.00/1.00':>10}")
            ratio = f"{fu[0] / st[0]:.2f}/{fu[1] / st[1]:.2f}"
            print(
                f"{path:7} {mis:8.1f} {'functional':11} {fu[0]:8.2f} {fu[1]:9.2f} {ratio:>10}"
                f"  accepted {ok}/{len(rs)}"
            )
            if path == "fusion":
                ratio = f"{lv[0] / st[0]:.2f}/{lv[1] / st[1]:.2f}"
                n_live = sum(r.live_accepted for r in rs)
                at = [r.live_accepted_s for r in rs if np.isfinite(r.live_accepted_s)]
                when = f", first applied at {np.median(at):.1f} s (median)" if at else ""
                print(
                    f"{path:7} {mis:8.1f} {'live':11} {lv[0]:8.2f} {lv[1]:9.2f} {ratio:>10}"
                    f"  accepted {n_live}/{len(rs)}{when}"
                )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
