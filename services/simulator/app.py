"""`kinestream simulate`: N Imocap-GIS units doing the Table 4 protocol, sent as IMC1 over UDP.

Everything is generated up front (vectorised), the truth, Motive and config files are written,
then the datagrams go out on schedule; the sent log and summary are written at the end (also
after Ctrl-C, counting what was actually sent).
"""

from __future__ import annotations

import argparse
import datetime as dt
import signal
import threading
from pathlib import Path

import numpy as np

from runtime.cli import flags
from runtime.settings import load_settings
from schemas.errors import KinestreamError
from services.simulator.core import simulate_session
from services.simulator.impair import plan_impairments
from services.simulator.motive import PATIENT_SPACING_M, MotiveSubject, write_motive_csv
from services.simulator.outputs import UnitRun, clinic_toml, summarize, write_json, write_truth
from services.simulator.sender import open_sender_socket, send_datagrams
from services.simulator.settings import SimulatorSettings
from services.simulator.wire import SEQ_MOD, format_frames

MAX_START_DELAY_S = 0.5  # units are switched on one after the other


class SimulateError(KinestreamError):
    """Invalid simulator arguments."""


# Settings fields set by flags of the same name (dashes for underscores).
_FLAGS = (
    "host", "port", "broadcast", "units", "unit_prefix", "arms", "kind", "rate", "speed",
    "duration", "seed", "misalign_deg", "gyro_bias_dps", "noise", "mag_disturbance", "static_s",
    "status_every", "loss", "dup", "reorder", "site", "joint",
)  # fmt: skip


def add_arguments(p: argparse.ArgumentParser) -> None:
    # Defaults live in SimulatorSettings (flags > KINESTREAM_SIMULATE_* > defaults).
    t = p.add_argument_group("transport")
    t.add_argument(
        "--host", help="destination (unset: 127.0.0.1, or 255.255.255.255 with --broadcast)"
    )
    t.add_argument("--port", type=int, help="destination UDP port")
    t.add_argument("--broadcast", action="store_true", default=None, help="enable SO_BROADCAST")
    t.add_argument("--speed", help="realtime, max or a factor of real time")
    u = p.add_argument_group("units and session")
    u.add_argument("--units", type=int, help="number of simulated units")
    u.add_argument("--unit-prefix", help="unit ids are <prefix><NN>")
    u.add_argument(
        "--arms",
        choices=["alternate", "right", "left"],
        help="each unit's arm (alternate: right, left, right, ...)",
    )
    u.add_argument("--kind", choices=["R", "Q", "E"], help="record kind sent")
    u.add_argument(
        "--joint",
        choices=["elbow", "knee", "wrist", "shoulder"],
        help="the joint the two sensors span, with its functional movement",
    )
    u.add_argument("--rate", type=int, choices=[30, 60, 120], help="sample rate, Hz")
    u.add_argument("--duration", type=float, help="session length, s (default: whole protocol)")
    u.add_argument("--seed", type=int, help="random seed")
    u.add_argument("--static-s", type=float, help="initial calibration pose, s")
    u.add_argument("--status-every", type=float, help="S record period, s (0: none)")
    s = p.add_argument_group("sensor errors")
    s.add_argument("--misalign-deg", type=float, help="mounting error magnitude")
    s.add_argument("--gyro-bias-dps", type=float, help="gyroscope bias magnitude")
    s.add_argument("--noise", type=float, help="sensor noise scale, 0 = none")
    s.add_argument("--mag-disturbance", action="store_true", default=None)
    n = p.add_argument_group("network impairments (probabilities per datagram)")
    n.add_argument("--loss", type=float, help="drop")
    n.add_argument("--dup", type=float, help="send twice")
    n.add_argument("--reorder", type=float, help="swap with the next one")
    o = p.add_argument_group("output files")
    o.add_argument("--truth", help="ground truth .npz")
    o.add_argument("--motive", help="OptiTrack Motive-style CSV of the segments")
    o.add_argument("--sent-log", help="every record line sent, in wire order")
    o.add_argument("--summary-json", help="per-sensor counts")
    o.add_argument("--write-config", help="a matching clinic TOML")
    o.add_argument("--site", help="site name for --write-config")
    o.add_argument("--dry-run", action="store_true", help="write the files, send nothing")


def settings_from_args(args: argparse.Namespace) -> SimulatorSettings:
    return load_settings(SimulatorSettings, **flags(args, *_FLAGS))


def _arm(mode: str, i: int) -> str:
    if mode == "alternate":
        return "right" if i % 2 == 0 else "left"
    return mode


def build_runs(cfg: SimulatorSettings) -> list[UnitRun]:
    """Simulate every unit and plan its datagrams (pure; no I/O)."""
    runs = []
    for i in range(cfg.units):
        unit = f"{cfg.unit_prefix}{i:02d}"
        if len(unit) > 32:
            raise SimulateError(f"unit id {unit!r} is longer than 32 characters")
        rng = np.random.default_rng([cfg.seed, i, 1])
        session = simulate_session(
            arm=_arm(cfg.arms, i),
            rate_hz=float(cfg.rate),
            seed=int(np.random.SeedSequence([cfg.seed, i]).generate_state(1)[0]),
            misalign_deg=cfg.misalign_deg,
            gyro_bias_dps=cfg.gyro_bias_dps,
            noise=cfg.noise,
            mag_disturbance=cfg.mag_disturbance,
            static_s=cfg.static_s,
            duration_s=cfg.duration,
            joint=cfg.joint,
        )
        # Random seq starts placed so that seq wraps during the session (receivers must cope).
        n_rec = session.n + int(np.ceil(session.n / session.rate_hz)) + 1
        seq_start = tuple(int(SEQ_MOD - rng.integers(1, max(2, n_rec))) for _ in range(2))
        wire = format_frames(
            session,
            unit=unit,
            kind=cfg.kind,
            seq_start=seq_start,
            status_every_s=cfg.status_every,
            battery=int(rng.integers(60, 101)),
            q_noise_deg=0.2 * cfg.noise,
            rng=rng,
        )
        plan = plan_impairments(
            len(wire.lines), loss=cfg.loss, dup=cfg.dup, reorder=cfg.reorder, rng=rng
        )
        delay = float(rng.uniform(0.0, MAX_START_DELAY_S))
        runs.append(UnitRun(unit=unit, session=session, wire=wire, plan=plan, start_delay_s=delay))
    return runs


def merge_schedule(runs: list[UnitRun]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Merge every unit's wire order by due time: (unit index, datagram index, due s), (M,)."""
    units, dgrams, due = [], [], []
    for i, r in enumerate(runs):
        order = r.plan.order
        # A late datagram goes out right after the one that overtook it, never early.
        t = r.start_delay_s + np.maximum.accumulate(r.wire.t_s[order]) if len(order) else order
        units.append(np.full(len(order), i))
        dgrams.append(order)
        due.append(np.asarray(t, dtype=np.float64))
    u, d, t = np.concatenate(units), np.concatenate(dgrams), np.concatenate(due)
    idx = np.argsort(t, kind="stable")
    return u[idx], d[idx], t[idx]


def run(ns: argparse.Namespace) -> int:
    """SIGINT and SIGTERM end the sending (what was sent is summarised), whatever this process
    inherited: a shell's background job (and all it starts) begins with SIGINT ignored, so
    Ctrl-C or a test's SIGINT would otherwise go unheard until every datagram was sent."""
    stop = threading.Event()
    signals = (signal.SIGINT, signal.SIGTERM)
    previous = [signal.signal(sig, lambda *_: stop.set()) for sig in signals]
    try:
        return _simulate(ns, stop=stop)
    finally:
        for sig, handler in zip(signals, previous, strict=True):
            signal.signal(sig, handler)


def _simulate(ns: argparse.Namespace, *, stop: threading.Event) -> int:
    start_wall = dt.datetime.now()
    cfg = settings_from_args(ns)
    runs = build_runs(cfg)
    u_idx, d_idx, due = merge_schedule(runs)

    if ns.truth:
        write_truth(ns.truth, runs)
    if ns.motive:
        subjects = [
            MotiveSubject(
                unit=r.unit,
                session=r.session,
                motive_t0_s=r.start_delay_s,
                origin_m=np.array([PATIENT_SPACING_M * i, 0.0, 0.0]),
            )
            for i, r in enumerate(runs)
        ]
        end = max(r.start_delay_s + r.session.t_s[-1] for r in runs) + 0.5
        write_motive_csv(
            ns.motive,
            subjects,
            duration_s=end,
            start=start_wall,
            rng=np.random.default_rng([cfg.seed, 999]),
        )
    if ns.write_config:
        Path(ns.write_config).write_text(
            clinic_toml(runs=runs, site=cfg.site, port=cfg.port), encoding="utf-8"
        )

    payloads = [
        runs[u].wire.payload(d) for u, d in zip(u_idx.tolist(), d_idx.tolist(), strict=True)
    ]
    n_sent = 0
    if not ns.dry_run:
        host = cfg.host or ("255.255.255.255" if cfg.broadcast else "127.0.0.1")
        with open_sender_socket(broadcast=cfg.broadcast) as sock:
            n_sent = send_datagrams(
                sock, (host, cfg.port), payloads, due, speed=cfg.speed_factor(), stop=stop
            )
    # A dry run logs and summarises the plan as if it had all been sent.
    n_out = len(payloads) if ns.dry_run else n_sent
    complete = n_out == len(payloads)
    sent_u, sent_d = u_idx[:n_out], d_idx[:n_out]
    n_records = sum(
        len(runs[u].wire.lines[d]) for u, d in zip(sent_u.tolist(), sent_d.tolist(), strict=True)
    )

    if ns.sent_log:
        with open(ns.sent_log, "w", encoding="ascii") as f:
            for u, d in zip(sent_u.tolist(), sent_d.tolist(), strict=True):
                f.write("\n".join(runs[u].wire.lines[d]) + "\n")
    if ns.summary_json:
        per_unit = [sent_d[sent_u == i] for i in range(len(runs))]
        summary = {
            "datagrams": int(n_out),
            "records": int(n_records),
            "complete": bool(complete),
            "units": summarize(runs, per_unit, complete=complete),
        }
        write_json(ns.summary_json, summary)
    verb = "dry run, would send" if ns.dry_run else "sent"
    print(f"simulate: {verb} {n_out} datagrams, {n_records} records", flush=True)
    return 0
