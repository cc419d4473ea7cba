"""Files the simulator writes besides the wire: truth .npz, clinic TOML, summary counts."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.simulator.core import SimSession
from services.simulator.impair import ImpairPlan
from services.simulator.wire import WireStream


@dataclass
class UnitRun:
    """One simulated unit: its id, truth, datagrams, impairments and start delay.

    `start_delay_s` true seconds between the simulator start (Motive time 0) and the unit's
    session time t_s = 0; it is also the truth file's `motive_t0_s`.
    """

    unit: str
    session: SimSession
    wire: WireStream
    plan: ImpairPlan
    start_delay_s: float


def write_truth(path: str | Path, runs: list[UnitRun]) -> None:
    """One .npz: `units` (U,) ids, then per unit keys `<unit>/...`.

    SimSession arrays under their field names (`t_s`, `t_us`, `phase`, `sensor_quat` (2, N, 4)
    wxyz, `mount_true` (2, 4), `mount_nominal_deg`, `gyro_bias` rad/s, `acc`, `gyr`, `mag`,
    `mag_disturbed`, `heading_deg`, `clock_offset_us`, `clock_drift_ppm`), the angle columns
    (`<arm>_elbow_flexion_deg`, ...), `segment_quat/<segment>` (N, 4), `reps_exercise` (R,),
    `reps_t_s` (R, 2), `arm`, `rate_hz` and `motive_t0_s` (motive_time = t_s + motive_t0_s).
    """
    arrays: dict[str, np.ndarray] = {"units": np.array([r.unit for r in runs])}
    for r in runs:
        s, u = r.session, r.unit
        arrays |= {
            f"{u}/arm": np.array(s.arm),
            f"{u}/rate_hz": np.array(s.rate_hz),
            f"{u}/t_s": s.t_s,
            f"{u}/t_us": s.t_us,
            f"{u}/phase": s.phase,
            f"{u}/sensor_quat": s.sensor_quat,
            f"{u}/mount_true": s.mount_true,
            f"{u}/mount_nominal_deg": s.mount_nominal_deg,
            f"{u}/gyro_bias": s.gyro_bias,
            f"{u}/acc": s.acc,
            f"{u}/gyr": s.gyr,
            f"{u}/mag": s.mag,
            f"{u}/mag_disturbed": s.mag_disturbed,
            f"{u}/heading_deg": np.array(s.heading_deg),
            f"{u}/clock_offset_us": np.array(s.clock_offset_us, dtype=np.int64),
            f"{u}/clock_drift_ppm": np.array(s.clock_drift_ppm),
            # Motive time of this unit's t_s = 0: motive_time = t_s + motive_t0_s.
            f"{u}/motive_t0_s": np.array(r.start_delay_s),
            f"{u}/reps_exercise": np.array([e for e, _, _ in s.reps]),
            f"{u}/reps_t_s": np.array([[a, b] for _, a, b in s.reps]).reshape(-1, 2),
        }
        arrays |= {f"{u}/{col}": v for col, v in s.angles.items()}
        arrays |= {f"{u}/segment_quat/{seg}": q for seg, q in s.segment_quat.items()}
    np.savez_compressed(path, **arrays)


def clinic_toml(*, runs: list[UnitRun], site: str, port: int) -> str:
    """A clinic configuration (schemas.config) with one bed per unit."""
    out = [f'site = "{site}"', "auto_calibrate = true", "", "[ingest]"]
    out += ['host = "127.0.0.1"', f"port = {port}", ""]
    for i, r in enumerate(runs):
        out += ["[[beds]]", f'id = "bed-{i + 1}"', f'patient = "p-{i + 1:03d}"']
        for sensor, seg in enumerate(r.session.segments):
            mount = ", ".join(f"{v:g}" for v in r.session.mount_nominal_deg[sensor])
            out += ["[[beds.sensors]]", f'unit = "{r.unit}"', f"sensor = {sensor}"]
            out += [f'segment = "{seg}"', f"mount_deg = [{mount}]"]
        out.append("")
    return "\n".join(out)


def summarize(runs: list[UnitRun], sent: list[np.ndarray], *, complete: bool) -> list[dict]:
    """Per-unit, per-sensor record counts of what was generated and put on the wire.

    `reordered` counts records that arrive behind a newer one of the same sensor (a datagram
    swapped with a status datagram delays only sensor 0's record, so it may differ per sensor).

    `sent[i]` datagram indices of unit i in the order actually sent; when not `complete`
    (interrupted), only datagrams generated up to the last one sent count as generated.
    """
    units = []
    for r, order in zip(runs, sent, strict=True):
        n = len(r.wire.lines)
        gen = np.ones(n, dtype=bool) if complete else np.arange(n) <= (order.max(initial=-1))
        seen = np.zeros(n, dtype=bool)
        seen[order] = True
        sensors = []
        for k in (0, 1):
            per = r.wire.sensors[:, k]
            generated = int(per[gen].sum())
            unique = int(per[seen].sum())
            # This sensor's records in wire order (at most one per datagram; datagram index
            # grows with seq): late = first copy behind the newest seen, as a receiver counts.
            mine = order[per[order] > 0]
            first = np.zeros(len(mine), dtype=bool)
            first[np.unique(mine, return_index=True)[1]] = True
            newest = np.maximum.accumulate(np.r_[-1, mine[:-1]]) if len(mine) else mine
            sensors.append(
                {
                    "sensor": k,
                    "generated": generated,
                    "sent_unique": unique,
                    "dropped": generated - unique,
                    "duplicated": int(len(mine) - first.sum()),
                    "reordered": int((first & (mine < newest)).sum()),
                    "status": int(per[r.wire.is_status & gen].sum()),
                }
            )
        units.append({"unit": r.unit, "arm": r.session.arm, "sensors": sensors})
    return units


def write_json(path: str | Path, obj: object) -> None:
    Path(path).write_text(json.dumps(obj, indent=2) + "\n", encoding="utf-8")
