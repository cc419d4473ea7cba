"""Knee, wrist and shoulder accuracy with the functional calibration, on simulated sessions.

    python benchmarks/functional_joints.py [--joints knee,wrist,shoulder] [--seeds 0,1,2,3]
        [--misalign 0,3,6,10] [--rate 60] [--arm right] [--bound] [--progressive DEG]

Per joint the simulator's functional protocol (`services/simulator/protocol_joints.py`: knee
curls and tibial rotation at 90°, wrist flexion-extension, shoulder pendulum swings), with a
mounting error of the given size about a random axis per seed, goes through fusion's own
engine (session clock, VQF 9D, the auto static calibration on the first still window) and the
kinematics pipeline (`BedKinematics`: alignment, angles, the live functional calibration as the
engine attempts it). RMSE (deg) against the simulator's truth of the joint's two angles over
every sample after the static calibration: the static frames alone ("static"), the functional
estimate from the whole session applied to all of it ("functional", as `kinestream reprocess`
does), what the live pipeline published ("live": static frames until its estimate is accepted while
the first hinge repetition rises, from `--progressive DEG` above its rest on, the service's
`FunctionalParams.progressive_range_deg` by default; `--progressive 0`: at that repetition's
end) and the live angles from that
acceptance on ("live_after", mean over the sessions where it was accepted); `--bound`: the
whole-session estimate applied from a moment on (the first repetition's rise through 20, 30,
45, 60° of the hinge, and 0.5 s after, its peak, the end of repetitions 1-3), static frames
before (the best a live acceptance then could do). The ratio
column is against the static row of the same block (same run). `movements="none"` sessions
check that nothing is corrected without the movement (the tests,
tests/unit/test_functional_joints.py, use the same code).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.accuracy import LATENCY_NS, T0_NS, fusion_to_kinematics, imu_batches, sim_fusion
from schemas.joints import JOINTS
from schemas.messages import Calibration
from services.kinematics.align import JointAligner
from services.kinematics.angles import euler, joint_frame_quat, motions_from_euler, relative_quat
from services.kinematics.functional import FunctionalParams, FunctionalResult, estimate_joint
from services.kinematics.pipeline import BedKinematics, Params
from services.simulator.body import SECOND_MOTION
from services.simulator.core import SimSession, simulate_session


@dataclass
class JointResult:
    """RMSE (deg) of the joint's hinge and second angle: static, whole-session functional,
    live; the whole-session estimate; the live pipeline's calibration messages."""

    joint: str
    static: tuple[float, float]
    functional: tuple[float, float]
    live: tuple[float, float]
    estimate: FunctionalResult
    live_after: tuple[float, float] = (np.nan, np.nan)  # live, from its first acceptance on
    messages: list[Calibration] = field(default_factory=list)
    static_cal: Calibration | None = None
    samples: int = 0
    # The whole-session estimate applied from a moment of the session on, the static frames
    # before it (what the best live acceptance at that moment could give): name -> RMSE.
    applied_from: dict[str, tuple[float, float]] = field(default_factory=dict)

    @property
    def live_accepted(self) -> bool:
        return any(m.method == "functional" and m.ok for m in self.messages)


def _rms(a: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(a))))


def columns(s: SimSession, joint: str) -> tuple[str, str]:
    """The joint's two evaluated columns: its hinge motion and the simulator's second one."""
    cols = JOINTS[joint].columns(s.arm)
    return cols[0], cols[SECOND_MOTION[joint]]


def truth_at(s: SimSession, joint: str, t_true_s: np.ndarray) -> np.ndarray:
    """(M, 2) truth angles (deg) of `columns` at true times (M,) s."""
    return np.column_stack([np.interp(t_true_s, s.t_s, s.angles[c]) for c in columns(s, joint)])


def _motions(joint: str, q: np.ndarray, correction=None) -> np.ndarray:
    """(M, 2) deg: the evaluated motions of mirrored relative orientations (M, 4)."""
    j = JOINTS[joint]
    m = motions_from_euler(j, euler(j, joint_frame_quat("right", q, correction=correction)))
    return np.rad2deg(m[:, [0, SECOND_MOTION[joint]]])


def session(
    joint: str, *, misalign: float, seed: int, rate: float = 60.0, arm: str = "right", **kw
) -> SimSession:
    return simulate_session(
        joint=joint, arm=arm, rate_hz=rate, seed=seed, misalign_deg=misalign, **kw
    )


def through_fusion(
    s: SimSession, joint: str, *, batch: int = 6, seed: int = 0, params: Params | None = None
) -> JointResult:
    """Raw IMU -> fusion engine -> segments -> kinematics (module docstring; `params` the
    live pipeline's tuning)."""
    live = BedKinematics(site="bench", bed="bed-1", params=params)
    aligner = JointAligner()
    rng = np.random.default_rng(seed)
    feeds = [imu_batches(s, i, batch=batch, rng=rng) for i in range(2)]
    static: Calibration | None = None
    published: list[np.ndarray] = []
    messages: list[Calibration] = []
    # `static` after the loop: the static calibration the session ended with.
    for _, static, joints in fusion_to_kinematics(s, sim_fusion(s), feeds, live, aligner):  # noqa: B007
        published += joints
        messages += live.try_functional(news_only=True)
    published += [x for _, x in live.process(now_ns=0, flush=True)]
    messages += live.try_functional()
    if static is None:
        raise RuntimeError("fusion never calibrated the simulated session")
    a = aligner.pull(flush=True)
    t_true = (a.t_ns - T0_NS - LATENCY_NS) * 1e-9
    q = joint_frame_quat(s.arm, relative_quat(a.q_prox, a.q_dist))
    truth = truth_at(s, joint, t_true)
    est = estimate_joint(joint, a.t_ns, q)
    err_s = _motions(joint, q) - truth
    err_f = (_motions(joint, q, est.correction) if est.ok else _motions(joint, q)) - truth
    hinge = [r for r in s.reps if r[0] == s.reps[0][0]] if s.reps else []
    moments = {"start": -np.inf}
    if hinge:
        # The simulator's hinge strokes are symmetric: the peak is halfway.
        t0, t1 = hinge[0][1], (hinge[0][1] + hinge[0][2]) / 2
        h = np.abs(s.angles[columns(s, joint)[0]])
        rise = (s.t_s >= t0) & (s.t_s <= t1)
        for deg in (20, 30, 45, 60):  # the first repetition's rise through this hinge angle
            over = np.flatnonzero(rise & (h >= deg))
            if len(over):
                moments[f"rep 1 at {deg}°"] = float(s.t_s[over[0]])
                moments[f"rep 1 at {deg}° + 0.5 s"] = float(s.t_s[over[0]]) + 0.5
        moments["rep 1 peak"] = t1
        moments |= {f"rep {k + 1} end": hinge[k][2] for k in range(min(3, len(hinge)))}
    applied_from = {}
    for name, t_from in moments.items():
        e = np.where((t_true < t_from)[:, None], err_s, err_f)
        applied_from[name] = (_rms(e[:, 0]), _rms(e[:, 1]))
    j = np.concatenate(published)
    j = j[j["t_ns"] > static.t_ns]
    got = np.rad2deg(j["angles"][:, [0, SECOND_MOTION[joint]]])
    err_l = got - truth_at(s, joint, (j["t_ns"] - T0_NS - LATENCY_NS) * 1e-9)
    first = [m.t_ns for m in messages if m.ok]
    after = j["t_ns"] >= first[0] if first else np.zeros(len(j), dtype=bool)
    live_after = (np.nan, np.nan)
    if after.any():
        live_after = (_rms(err_l[after, 0]), _rms(err_l[after, 1]))
    return JointResult(
        joint=joint,
        static=(_rms(err_s[:, 0]), _rms(err_s[:, 1])),
        functional=(_rms(err_f[:, 0]), _rms(err_f[:, 1])),
        live=(_rms(err_l[:, 0]), _rms(err_l[:, 1])),
        live_after=live_after,
        estimate=est,
        messages=messages,
        static_cal=static,
        samples=len(t_true),
        applied_from=applied_from,
    )


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--joints", default="knee,wrist,shoulder")
    p.add_argument("--seeds", default="0,1,2,3")
    p.add_argument("--misalign", default="0,3,6,10")
    p.add_argument("--rate", type=float, default=60.0)
    p.add_argument("--arm", default="right")
    p.add_argument(
        "--bound",
        action="store_true",
        help="also the whole-session estimate applied from the start, the first hinge "
        "repetition's rise and peak, the end of repetitions 1-3 (the best a live acceptance "
        "then gives)",
    )
    p.add_argument(
        "--progressive",
        type=float,
        default=FunctionalParams().progressive_range_deg,
        help="the live estimate of the first repetition while it rises, from this many "
        "degrees above its rest (default: the service's; 0: at its end)",
    )
    a = p.parse_args()
    seeds = [int(x) for x in a.seeds.split(",")]
    params = Params(functional_params=FunctionalParams(progressive_range_deg=a.progressive))
    print(
        f"RMSE vs simulator truth, deg ({a.arm} side, {a.rate:g} Hz, seeds {a.seeds}), fusion path"
    )
    print(f"{'joint':8} {'angles':28} {'mis':>4} {'method':10} {'a1':>6} {'a2':>6} {'ratio':>10}")
    for joint in a.joints.split(","):
        for mis in (float(x) for x in a.misalign.split(",")):
            rs = [
                through_fusion(
                    session(joint, misalign=mis, seed=k, rate=a.rate, arm=a.arm),
                    joint,
                    params=params,
                )
                for k in seeds
            ]
            names = "/".join(
                c.removeprefix(f"{a.arm}_").removesuffix("_deg")
                for c in columns(session(joint, misalign=mis, seed=seeds[0], duration_s=1.0), joint)
            )
            st = np.mean([r.static for r in rs], axis=0)
            for method in ("static", "functional", "live", "live_after"):
                vs = [getattr(r, method) for r in rs]
                vs = [v for v in vs if np.all(np.isfinite(v))] or [(np.nan, np.nan)]
                v = np.mean(vs, axis=0)
                ratio = f"{v[0] / st[0]:.2f}/{v[1] / st[1]:.2f}"
                extra = ""
                if method == "functional":
                    extra = f"  accepted {sum(r.estimate.ok for r in rs)}/{len(rs)}"
                elif method == "live":
                    extra = f"  accepted {sum(r.live_accepted for r in rs)}/{len(rs)}"
                elif method == "live_after":
                    extra = "  (the accepted sessions, from the acceptance on)"
                print(
                    f"{joint:8} {names:28} {mis:4.0f} {method:10} {v[0]:6.2f} {v[1]:6.2f} "
                    f"{ratio:>10}{extra}"
                )
            if a.bound:
                for name in rs[0].applied_from:
                    v = np.mean([r.applied_from[name] for r in rs], axis=0)
                    print(
                        f"{joint:8} {names:28} {mis:4.0f} {'from ' + name:10} {v[0]:6.2f} "
                        f"{v[1]:6.2f}  (the whole-session estimate applied from then on)"
                    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
