"""`kinestream export FILE.mcap --csv OUT.csv [--opensim DIR]`: a session as plain text.

CSV: `t_s` (session clock seconds since the session start) then one column per analytical
unit of motion (`right_elbow_flexion_deg`, ...). OpenSim: `<session>.mot` (joint angles,
degrees) and `<session>.sto` (OpenSense quaternions of the segments).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from recording.reader import RecordedSession, open_recording
from schemas import keys
from schemas.batches import SEGMENT
from schemas.errors import KinestreamError
from services.recorder.export_csv import joint_table, write_csv
from services.recorder.opensim import common_grid, write_mot, write_sto


def session_start_ns(rs: RecordedSession, first_sample_ns: int | None) -> int:
    """The session start: the recorder's start time, or an earlier first sample."""
    start = rs.start_ns()
    if start is None:
        return int(first_sample_ns or 0)
    return min(start, first_sample_ns) if first_sample_ns is not None else start


def export_csv(rs: RecordedSession, out: Path) -> tuple[int, int]:
    t_ns, cols = rs.joint_angles()
    t0 = session_start_ns(rs, int(t_ns[0]) if len(t_ns) else None)
    header, table = joint_table(t_ns=t_ns, columns=cols, t0_ns=t0)
    with open(out, "w", encoding="utf-8", newline="\n") as f:
        rows = write_csv(f, header, table)
    return rows, len(header) - 1


def output_name(rs: RecordedSession) -> str:
    """The files' base name: the session id, else the file's stem. Either comes from a file
    that may have been crafted: only the key grammar's characters, so nothing can name a path
    outside the output directory (`../../x`)."""
    name = rs.metadata.get("kinestream.session", {}).get("session_id") or rs.path.stem
    try:
        return keys.check_id(name, what="session id")
    except ValueError as err:
        raise KinestreamError(f"{rs.path}: refusing to export: {err}") from None


def export_opensim(rs: RecordedSession, out_dir: Path) -> list[Path]:
    name = output_name(rs)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    t_ns, cols = rs.joint_angles()
    segs = rs.batch_arrays(SEGMENT)
    firsts = [int(t_ns[0])] if len(t_ns) else []
    firsts += [int(a["t_ns"].min()) for a in segs.values() if len(a)]
    t0 = session_start_ns(rs, min(firsts) if firsts else None)
    if cols:
        _, table = joint_table(t_ns=t_ns, columns=cols, t0_ns=t0)
        header, _ = joint_table(
            t_ns=t_ns[:0], columns={k: v[:0] for k, v in cols.items()}, t0_ns=t0
        )
        p = out_dir / f"{name}.mot"
        with open(p, "w", encoding="utf-8", newline="\n") as f:
            write_mot(
                f,
                name=name,
                t_s=table[:, 0],
                columns={c: table[:, 1 + i] for i, c in enumerate(header[1:])},
            )
        written.append(p)
    streams = {t.rsplit("/", 1)[-1]: (a["t_ns"], a["quat"]) for t, a in segs.items()}
    grid, quats = common_grid(streams)
    if len(grid) >= 2:
        rate = 1e9 / float(np.median(np.diff(grid)))
        p = out_dir / f"{name}.sto"
        with open(p, "w", encoding="utf-8", newline="\n") as f:
            write_sto(f, t_s=(grid - t0) * 1e-9, quats=quats, data_rate_hz=rate)
        written.append(p)
    return written


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", help="a recorded session (.mcap)")
    p.add_argument("--csv", help="write joint angles here (t_s then <side>_<joint>_<motion>_deg)")
    p.add_argument("--opensim", help="write <session>.mot and <session>.sto into this directory")


def run(args: argparse.Namespace) -> int:
    if not args.csv and not args.opensim:
        raise KinestreamError("nothing to do: give --csv OUT.csv and/or --opensim DIR")
    rs = open_recording(args.file)
    if rs.torn:
        print(
            f"warning: {args.file} is truncated ({rs.error or 'no footer'}); "
            "exporting what is readable (kinestream recover makes it whole)"
        )
    try:
        if args.csv:
            out = Path(args.csv)
            out.parent.mkdir(parents=True, exist_ok=True)
            rows, ncols = export_csv(rs, out)
            print(f"wrote {rows} rows x {ncols} joint-angle columns -> {out}")
        if args.opensim:
            for p in export_opensim(rs, Path(args.opensim)):
                print(f"wrote {p}")
    except OSError as err:
        raise KinestreamError(f"cannot write {err.filename or 'output'}: {err.strerror}") from None
    return 0
