"""Joint-angle accuracy of `kinestream reprocess` against the live pipeline, simulated sessions.

    python benchmarks/reprocess.py [--seeds 0,1,2,3] [--misalign 0,3,6,10] [--mag both]
        [--joint elbow|knee] [--heading magnetometer,joint,auto] [--6d] [--live-heading joint]
        [--rate 60] [--loss 0.05]

For each seed, mounting error (deg) and magnetic disturbance (off, on: the simulator's 20 µT
local field during part of the session), the same raw IMU records (accuracy.imu_batches: unit
clock, host times with 2 ms + 0-1 ms delay; `--loss`: that fraction of the datagrams lost at
random, a seeded draw of its own; a datagram is one frame, both sensors' records) go
1. live: through fusion's engine and kinematics' pipeline as `kinestream run` does (auto static
   calibration, live functional calibration), the published joint angles;
2. reprocess: `services.supervisor.reprocess.reprocess_bed` (offline VQF, whole-session clock,
   static calibration from the whole pose, functional calibration from every repetition).
   With `--live-heading`, the live bed's `heading` setting (kinematics' live filter).
   With `--heading`, once per heading mode (`reprocess_bed(heading=...)`: the elbow's relative
   heading from the filter, from the joint constraint, or auto); `--6d`: offline VQF without
   the magnetometer.
RMSE (deg) of elbow flexion and forearm pronation (`--joint knee`: knee flexion and rotation)
against the simulator's truth over the same samples: those after the live static calibration
applies. Mean over the seeds, and per mode
the worst seed's reprocess / live pronation ratio (>1: reprocessing was worse on that seed).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from accuracy import (
    LATENCY_NS,
    T0_NS,
    UNIT,
    fusion_to_kinematics,
    imu_batches,
    sim_bed,
    sim_fusion,
)

from services.fusion.offline import OfflineParams
from services.simulator.core import SimSession, simulate_session
from services.supervisor.reprocess import reprocess_bed


def truth_at(s: SimSession, t_true_s: np.ndarray) -> np.ndarray:
    """(M, 2) the truth of the session's joint (elbow flexion, pronation; knee flexion,
    rotation; ...: its first two columns), deg, at true times (M,) s."""
    cols = list(s.angles)[:2]
    return np.column_stack([np.interp(t_true_s, s.t_s, s.angles[c]) for c in cols])


def _rms(a: np.ndarray) -> tuple[float, float]:
    return float(np.sqrt(np.mean(a[:, 0] ** 2))), float(np.sqrt(np.mean(a[:, 1] ** 2)))


def live(
    s: SimSession, feeds: list[list[np.ndarray]], *, heading: str = "magnetometer"
) -> tuple[np.ndarray, np.ndarray, int]:
    """The live pipeline on the feeds (the bed's `heading` setting): joint times (M,) ns,
    angles (M, 2) rad and the session time its static calibration applies from."""
    from services.kinematics.pipeline import BedKinematics

    kin = BedKinematics(site="bench", bed="bed-1")
    static = None
    out = []
    # `static` after the loop: the static calibration the session ended with.
    for _, static, joints in fusion_to_kinematics(s, sim_fusion(s, heading=heading), feeds, kin):  # noqa: B007
        out += joints
        kin.try_functional(news_only=True)
    out += [x for _, x in kin.process(now_ns=0, flush=True)]
    if static is None:
        raise RuntimeError("the live pipeline never calibrated")
    j = np.concatenate(out)
    return j["t_ns"], j["angles"][:, :2], static.t_ns


def compare(
    s: SimSession,
    *,
    seed: int,
    headings: tuple[str, ...] = ("magnetometer",),
    mode9d: bool = True,
    live_heading: str = "magnetometer",
    loss: float = 0.0,
) -> tuple[tuple[float, float], list[tuple[float, float]]]:
    """(live, [reprocess per heading mode]) RMSE (flexion, pronation) in degrees on the same
    samples; the live bed's `heading` is `live_heading`; `loss` the fraction of datagrams lost
    (neither live nor the recording has them)."""
    rng = np.random.default_rng(seed)
    feeds = [imu_batches(s, i, batch=6, rng=rng) for i in range(2)]
    if loss > 0:  # frames lost: both sensors' records of a frame travel in one datagram
        kept = np.random.default_rng(10_000 + seed).random(s.n) >= loss
        parts = np.split(kept, np.cumsum([len(b) for b in feeds[0]])[:-1])
        feeds = [[b[m] for b, m in zip(f, parts, strict=True) if m.any()] for f in feeds]
    t_live, a_live, cal_ns = live(s, feeds, heading=live_heading)
    bed = sim_bed(s)
    raw = {(UNIT, i): np.concatenate(feeds[i]) for i in range(2)}
    m_live = t_live > cal_ns
    t_live_true = (t_live[m_live] - T0_NS - LATENCY_NS) * 1e-9
    t0 = float(t_live_true.min())
    e_live = np.rad2deg(a_live[m_live]) - truth_at(s, t_live_true)
    reps = []
    for h in headings:
        rp = reprocess_bed(raw, bed, site="bench", heading=h, params=OfflineParams(mode9d=mode9d))
        (j,) = rp.joints.values()  # the session's one joint
        o = rp.orientations[(UNIT, 1)]
        # Reprocessed session times back to true time through the unit clock (its own mapping).
        us = np.interp(j.t_ns, o["t_ns"], o["t_us"].astype(np.float64))
        t_true = s.unit_time_to_true(np.rint(us).astype(np.int64))
        m_rep = t_true >= t0
        reps.append(_rms(np.rad2deg(j.angles[m_rep, :2]) - truth_at(s, t_true[m_rep])))
    return _rms(e_live), reps


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", default="0,1,2,3")
    p.add_argument("--misalign", default="0,3,6,10")
    p.add_argument("--mag", choices=["off", "on", "both"], default="both")
    p.add_argument("--rate", type=float, default=60.0)
    p.add_argument("--joint", default="elbow", help="the simulated joint: elbow, knee, ...")
    p.add_argument("--loss", type=float, default=0.0, help="fraction of datagrams lost")
    p.add_argument(
        "--heading",
        default="magnetometer",
        help="reprocess heading modes, comma-separated (magnetometer, joint, auto)",
    )
    p.add_argument("--6d", dest="mode6d", action="store_true", help="reprocess with 6D VQF")
    p.add_argument(
        "--live-heading",
        default="magnetometer",
        choices=["magnetometer", "joint", "auto"],
        help="the live bed's heading setting",
    )
    a = p.parse_args()
    seeds = [int(x) for x in a.seeds.split(",")]
    mags = {"off": [False], "on": [True], "both": [False, True]}[a.mag]
    heads = tuple(h.strip() for h in a.heading.split(",") if h.strip())
    vqf = "6D" if a.mode6d else "9D"
    print(f"{a.joint} RMSE vs simulator truth, deg (right side, {a.rate:g} Hz, seeds {a.seeds}"
          f", {a.loss:.0%} datagram loss)")  # fmt: skip
    print(f"live heading: {a.live_heading}; reprocess: offline VQF {vqf}, heading modes "
          f"{', '.join(heads)}")  # fmt: skip
    cols = "".join(f" {h[:11] + ' flex':>16} {'pron':>6} {'worst p':>7}" for h in heads)
    print(f"{'mag. dist.':10} {'misalign':>8} {'live flex':>9} {'pron':>6}{cols}")
    for mag in mags:
        for mis in (float(x) for x in a.misalign.split(",")):
            lv, rp = [], []
            for k in seeds:
                s = simulate_session(
                    arm="right",
                    rate_hz=a.rate,
                    seed=k,
                    misalign_deg=mis,
                    mag_disturbance=mag,
                    joint=a.joint,
                )
                x, y = compare(
                    s, seed=k, headings=heads, mode9d=not a.mode6d, live_heading=a.live_heading,
                    loss=a.loss,
                )  # fmt: skip
                lv.append(x)
                rp.append(y)
            lv_m = np.mean(lv, axis=0)
            rp_a = np.array(rp)  # (seeds, modes, 2)
            rp_m = rp_a.mean(axis=0)
            # The worst seed's reprocess / live ratio of pronation (>1: worse than live).
            worst = np.max(rp_a[:, :, 1] / np.array(lv)[:, None, 1], axis=0)
            row = "".join(
                f" {rp_m[i, 0]:16.2f} {rp_m[i, 1]:6.2f} {worst[i]:7.2f}" for i in range(len(heads))
            )
            print(f"{'on' if mag else 'off':10} {mis:8.1f} {lv_m[0]:9.2f} {lv_m[1]:6.2f}{row}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
