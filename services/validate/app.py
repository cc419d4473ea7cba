"""`kinestream validate FILE.mcap --reference take.csv`: a session against optical capture.

Prints a Table 5-like table (RMSE per motion, bias, limits of agreement) and writes the overlay
(paper Figures 9-10) and Bland-Altman plots plus a JSON summary next to the recording or in
`--out`.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from recording.format import META_ASSIGNMENT
from recording.reader import RecordedSession, open_recording
from services.validate.core import (
    ValidationResult,
    infer_side,
    resolve_rigid_bodies,
    validate_arrays,
)
from services.validate.metrics import format_table
from services.validate.motive import read_motive


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", metavar="FILE.mcap", help="a recorded bed session")
    p.add_argument("--reference", "-r", required=True, help="OptiTrack Motive CSV export")
    p.add_argument("--arm", help="rigid body on the upper arm (default: found by name)")
    p.add_argument("--forearm", help="rigid body on the forearm (default: found by name)")
    p.add_argument("--side", choices=["right", "left"], help="arm (default: from the recording)")
    p.add_argument(
        "--facing", default="+z", help="Motive axis the patient faces in the calibration pose"
    )
    p.add_argument("--up", default="+y", help="Motive vertical axis (Motive default +y)")
    p.add_argument("--max-lag", type=float, help="largest clock offset to search, seconds")
    p.add_argument(
        "--calib-window",
        nargs=2,
        type=float,
        metavar=("START", "END"),
        help="optical calibration pose, Motive seconds (default: the first still window)",
    )
    p.add_argument(
        "--include-uncalibrated",
        action="store_true",
        help="also compare the samples recorded before the first accepted IMU calibration",
    )
    p.add_argument("--out", help="output directory (default: next to the recording)")


def _segment_units(metadata: dict[str, dict[str, str]]) -> dict[str, str]:
    """segment -> unit id from the recording's assignment metadata (empty if unreadable)."""
    raw = metadata.get(META_ASSIGNMENT, {}).get("sensors", "")
    try:
        sensors = json.loads(raw) if raw else []
    except ValueError:
        return {}
    out: dict[str, str] = {}
    for s in sensors if isinstance(sensors, list) else []:
        if isinstance(s, dict) and "segment" in s and "unit" in s:
            out[str(s["segment"])] = str(s["unit"])
    return out


def first_calibration_ns(session: RecordedSession) -> int | None:
    """Session time of the first accepted calibration recorded, or None."""
    ok = [c.t_ns for c in session.calibrations() if c.ok]
    return min(ok) if ok else None


def write_outputs(result: ValidationResult, *, out_dir: Path, stem: str) -> list[Path]:
    """The overlay and Bland-Altman PNGs and the JSON summary; returns their paths."""
    from services.validate.plots import bland_altman_plot, overlay_plot

    out_dir.mkdir(parents=True, exist_ok=True)
    stats = {a.column: a for a in result.agreements}
    title = f"{result.side.capitalize()} arm: OptiTrack vs kinestream"
    paths = [
        overlay_plot(
            out_dir / f"{stem}.validation-overlay.png",
            t_s=result.t_s,
            imu=result.imu,
            ref=result.ref,
            stats=stats,
            title=title,
        ),
        bland_altman_plot(
            out_dir / f"{stem}.validation-bland-altman.png",
            imu=result.imu,
            ref=result.ref,
            stats=stats,
            title=f"Bland-Altman plot, {result.side} arm: IMU minus optical",
        ),
    ]
    js = out_dir / f"{stem}.validation.json"
    js.write_text(result.to_json() + "\n", encoding="utf-8")
    paths.append(js)
    return paths


def run(args: argparse.Namespace) -> int:
    rec = Path(args.recording)
    session = open_recording(rec)
    t_ns, angles = session.joint_angles()
    calibrated_from = None if args.include_uncalibrated else first_calibration_ns(session)
    if calibrated_from is not None:
        # Before the static calibration the angles use the nominal mounts (not the method).
        angles = {c: np.where(t_ns > calibrated_from, v, np.nan) for c, v in angles.items()}
    take = read_motive(args.reference)
    side = args.side or infer_side(angles)
    arm, forearm = resolve_rigid_bodies(
        take,
        arm=args.arm,
        forearm=args.forearm,
        units=_segment_units(session.metadata),
        side=side,
    )
    result = validate_arrays(
        t_ns=t_ns,
        angles=angles,
        take=take,
        arm=arm,
        forearm=forearm,
        side=side,
        facing=args.facing,
        up=args.up,
        max_lag_s=args.max_lag,
        calib_window_s=tuple(args.calib_window) if args.calib_window else None,
    )
    al = result.alignment
    print(f"recording: {rec} ({len(t_ns)} joint samples)")
    if calibrated_from is not None:
        n_pre = int(np.sum(t_ns <= calibrated_from))
        print(f"IMU calibration accepted {(calibrated_from - t_ns[0]) * 1e-9:.2f} s into the "
              f"recording: {n_pre} earlier samples left out")  # fmt: skip
    print(
        f"reference: {args.reference} (Motive {take.format_version}, {take.frame_rate_hz:g} Hz, "
        f"{take.n} frames; arm {arm!r}, forearm {forearm!r})"
    )
    w0, w1 = result.reference.calib_window_s
    print(f"optical calibration pose: {w0:.2f}-{w1:.2f} s of the take")
    print(
        f"alignment: Motive time = {al.offset_s:+.4f} s + IMU time x (1 {al.drift_ppm:+.1f} ppm)"
        f" (coarse lag {al.coarse_lag_s:+.3f} s, correlation {al.peak_corr:.3f}, "
        f"{int(al.window_used.sum())}/{len(al.window_t_s)} windows within "
        f"{al.window_rms_ms:.1f} ms rms)"
    )
    print()
    print(format_table(result.agreements))
    print()
    out_dir = Path(args.out) if args.out else rec.parent
    for p in write_outputs(result, out_dir=out_dir, stem=rec.stem):
        print(f"wrote {p}")
    return 0
