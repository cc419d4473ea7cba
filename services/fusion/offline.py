"""Offline fusion of a recorded session (pure: numpy in, numpy out), for `kinestream reprocess`.

Live, fusion sees each sample once, in arrival order, and must answer within a pass. A recorded
session has all of its raw samples at once, so each stage can use the future too:

- **Orientation**: `vqf.offlineVQF` (acausal: bias and rest estimation, magnetic disturbance
  rejection and the heading use past and future samples) on each sensor's uniformly sampled
  stream. Lost samples up to `resync_gap_s` are filled by linear interpolation (as live, so the
  filter always steps by its period; the filled steps are not output); a longer hole splits the
  stream into runs filtered separately (each run's first sample carries FLAG_RESYNC). The sample
  period is the unit clock's (`filters.estimate_period`), snapped to the unit's nominal rates.
  Without loss the filter gets exactly the recorded arrays, so the output equals a plain
  `offlineVQF(gyr, acc, mag, 1/rate)` bit for bit (benchmarks/fusion_broad.py --offline).
- **Session clock**: the lower envelope of host - unit time over the whole epoch, one line
  (`clock.fit_lower_envelope`), instead of the live clock's sliding 60 s window and slewed
  pieces: every sample maps through the same, best-informed model.
- **Static calibration**: every 2 s window on a 250 ms grid is checked like a live one
  (`calibration.check_bed`); the first run of consecutive passing windows is the calibration
  pose, and it is used whole (all of its still samples, not just the first 2 s), applied to
  the whole session. If the whole run does not pass as one window (it drifted), the first
  passing window is used, as live.

Unit reboots (t_us back by more than `reboot_back_s` in arrival order) split a sensor's data
into epochs, each with its own clock fit and filter runs.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import vqf

from schemas.batches import DEVICE_QUAT, FLAG_DEVICE, FLAG_RESYNC
from services.fusion.calibration import (
    BedCalibration,
    SensorWindow,
    Thresholds,
    calibrate_bed,
    check_bed,
)
from services.fusion.clock import fit_lower_envelope
from services.fusion.device import euler_to_quat, normalize_quat, pseudo_imu
from services.fusion.filters import NOMINAL_RATES_HZ, Orientations, estimate_period
from services.fusion.imu_filter import vqf_outputs


@dataclass(frozen=True)
class OfflineParams:
    """Tuning of the offline stages.

    mode9d: magnetometer (9D) or not (6D); resync_gap_s: longer holes start a new filter run;
    reboot_back_s: t_us going back by more than this (arrival order) is a unit reboot;
    nominal_rates_hz: periods within `snap_tol` of one of these rates snap to it exactly;
    vqf_params: VQF parameter overrides (None: defaults); clock_bucket_s, max_drift_ppm,
    min_drift_span_s: the session clock fit (as `clock.SessionClock`); window_s, step_s,
    settle_s: the static calibration's candidate windows (length, grid step, and how long after
    a sensor's first sample the first may start, s); thresholds: the stillness limits.
    """

    mode9d: bool = True
    resync_gap_s: float = 0.5
    reboot_back_s: float = 1.0
    nominal_rates_hz: tuple[float, ...] = NOMINAL_RATES_HZ
    snap_tol: float = 0.05
    vqf_params: dict[str, Any] | None = None
    clock_bucket_s: float = 1.0
    max_drift_ppm: float = 500.0
    min_drift_span_s: float = 2.0
    window_s: float = 2.0
    step_s: float = 0.25
    settle_s: float = 1.0
    thresholds: Thresholds = field(default_factory=Thresholds)


# --- epochs and streams -------------------------------------------------------------------------
def epoch_ids(t_us: np.ndarray, *, reboot_back_s: float = 1.0) -> np.ndarray:
    """Epoch number (N,) of each record of one unit in arrival order: a new epoch starts where
    t_us goes back by more than `reboot_back_s` from the newest seen (a unit reboot)."""
    t = np.asarray(t_us, dtype=np.int64)
    if len(t) == 0:
        return np.zeros(0, dtype=np.int64)
    newest = np.maximum.accumulate(t)
    back = np.concatenate([[False], t[1:] < newest[:-1] - int(reboot_back_s * 1e6)])
    return np.cumsum(back)


def sort_unique(samples: np.ndarray) -> np.ndarray:
    """One epoch of one sensor's records sorted by t_us, duplicate t_us dropped (first kept)."""
    part = samples[np.argsort(samples["t_us"], kind="stable")]
    tu = part["t_us"]
    return part[np.concatenate([[True], tu[1:] != tu[:-1]])] if len(part) else part


def period_s(t_us: np.ndarray, p: OfflineParams) -> float | None:
    """The sample period of a stream (N,) µs, snapped to the nominal rates (None: too short)."""
    return estimate_period(t_us, snap_hz=p.nominal_rates_hz, snap_tol=p.snap_tol)


def _filter(gyr: np.ndarray, acc: np.ndarray, mag: np.ndarray, ts: float, p: OfflineParams):
    c = np.ascontiguousarray
    g, a = c(gyr, dtype=np.float64), c(acc, dtype=np.float64)
    m = c(mag, dtype=np.float64) if p.mode9d else None
    if p.vqf_params:
        return vqf.offlineVQF(g, a, m, ts, dict(p.vqf_params))
    return vqf.offlineVQF(g, a, m, ts)


def _interpolate(x: np.ndarray, steps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows (M, 3) expanded to one per filter step (steps (M,), first 1), lost steps linearly
    interpolated; returns the expanded rows and each real row's index in them."""
    pos = np.cumsum(steps) - 1
    j = np.arange(int(pos[-1]) + 1)
    i = np.searchsorted(pos, j)  # the real row at or after each step
    prev = np.concatenate([x[:1], x[:-1]])
    frac = 1.0 - (pos[i] - j) / steps[i]
    return prev[i] + frac[:, None] * (x[i] - prev[i]), pos


def offline_orientations(
    samples: np.ndarray, *, period: float, p: OfflineParams | None = None
) -> Orientations:
    """Orientation of one epoch of one sensor (IMU records sorted by t_us, no duplicates) with
    `vqf.offlineVQF` at sample period `period` s (module docstring: holes, runs, flags)."""
    p = p or OfflineParams()
    t = samples["t_us"].astype(np.int64)
    n = len(t)
    acc, gyr, mag = samples["acc"], samples["gyr"], samples["mag"]
    p_us = period * 1e6
    dt = np.diff(t).astype(np.float64)
    steps = np.concatenate([[1], np.rint(dt / p_us).astype(np.int64)])
    # Closer than half a period to the previous sample: not a real frame step (dropped, as live).
    keep = steps >= 1
    if not keep.all():
        return offline_orientations(samples[keep], period=period, p=p)
    resync = np.concatenate([[True], dt > p.resync_gap_s * 1e6])
    quat = np.empty((n, 4))
    bias = np.empty((n, 3))
    flags = np.zeros(n, dtype=np.uint8)
    starts = np.flatnonzero(resync)
    ends = np.concatenate([starts[1:], [n]])
    for a, b in zip(starts.tolist(), ends.tolist(), strict=True):
        st = steps[a:b].copy()
        st[0] = 1
        if (st > 1).any():
            (g, pos), (ac, _), (m, _) = (_interpolate(x[a:b], st) for x in (gyr, acc, mag))
        else:
            g, ac, m, pos = gyr[a:b], acc[a:b], mag[a:b], None
        q, fl, bi = vqf_outputs(_filter(g, ac, m, period, p), mode9d=p.mode9d, rows=pos)
        quat[a:b], bias[a:b], flags[a:b] = q, bi, fl
        flags[a] |= FLAG_RESYNC
    return Orientations(t, quat, bias, flags, acc, gyr, mag, resync_at=int(starts[-1]))


def device_orientations(samples: np.ndarray) -> Orientations:
    """Kinds Q/E (the unit's on-board orientation, no raw data to filter again): one epoch of
    one sensor (sorted, no duplicates) as `Orientations` with FLAG_DEVICE, the pseudo readings
    of `device.pseudo_imu` for the calibration checks, as live."""
    names = samples.dtype.names or ()
    q = normalize_quat(samples["quat"]) if "quat" in names else euler_to_quat(samples["euler"])
    t = samples["t_us"].astype(np.int64)
    acc, gyr, mag = pseudo_imu(q, t)
    flags = np.full(len(q), FLAG_DEVICE, dtype=np.uint8)
    flags[:1] |= FLAG_RESYNC
    return Orientations(t, q, np.zeros((len(q), 3)), flags, acc, gyr, mag, resync_at=0)


def is_device(samples: np.ndarray) -> bool:
    """Records of kind Q or E (on-board orientation) rather than R (raw)."""
    names = samples.dtype.names or ()
    return "quat" in names or "euler" in names or samples.dtype == DEVICE_QUAT.dtype


# --- session clock ------------------------------------------------------------------------------
@dataclass(frozen=True)
class ClockFit:
    """Session time = 1000 t_us + c + s (t_us - origin_us), ns (c ns, s ns/µs)."""

    origin_us: int
    c: float
    s: float

    @property
    def drift_ppm(self) -> float:
        return self.s / 1000.0 * 1e6

    def map(self, t_us: np.ndarray) -> np.ndarray:
        """Session times (N,) int64 ns of unit times (N,) µs."""
        t = np.asarray(t_us, dtype=np.int64)
        return t * 1000 + np.rint(self.c + self.s * (t - self.origin_us)).astype(np.int64)


def fit_clock(
    t_us: np.ndarray, t_host_ns: np.ndarray, *, p: OfflineParams | None = None
) -> ClockFit:
    """One line under every (t_us, host - 1000 t_us) point of an epoch (all sensors of a unit):
    the minima per `clock_bucket_s` of unit time and their lower envelope (module docstring)."""
    p = p or OfflineParams()
    t = np.asarray(t_us, dtype=np.int64)
    y = np.asarray(t_host_ns, dtype=np.int64) - t * 1000
    origin = int(t.min())
    b = (t - origin) // max(int(p.clock_bucket_s * 1e6), 1)
    order = np.lexsort((y, b))  # per bucket, the lowest y first
    first = order[np.concatenate([[True], b[order][1:] != b[order][:-1]])]
    c, s = fit_lower_envelope(
        (t[first] - origin).astype(np.float64),
        y[first].astype(np.float64),
        max_slope=p.max_drift_ppm * 1e-6 * 1000.0,
        min_span_us=p.min_drift_span_s * 1e6,
    )
    return ClockFit(origin, c, s)


# --- static calibration over the whole session --------------------------------------------------
@dataclass
class SensorSeries(SensorWindow):
    """One sensor's whole session after offline fusion: a `calibration.SensorWindow` that
    spans all of it, and cuts the calibration windows out of it."""

    def window(self, start_ns: int, end_ns: int) -> SensorWindow:
        a = int(np.searchsorted(self.t_ns, start_ns, side="left"))
        b = int(np.searchsorted(self.t_ns, end_ns, side="right"))
        sl = slice(a, b)
        return SensorWindow(
            self.unit, self.sensor, self.segment, self.mount, self.t_ns[sl], self.quat[sl],
            self.acc[sl], self.gyr[sl], self.mag[sl], self.bias[sl], self.period_s,
        )  # fmt: skip


@dataclass
class SessionCalibration:
    """The static calibration chosen for a session: the result, its window (session ns; 0, 0
    when refused), how many grid windows passed, and the first refusal reason seen."""

    result: BedCalibration
    start_ns: int
    end_ns: int
    windows_passed: int
    first_refusal: str | None


def candidate_windows(series: list[SensorSeries], p: OfflineParams) -> list[tuple[int, int]]:
    """(start, end) ns of every `window_s` window on a `step_s` grid where all sensors have
    data, from `settle_s` after the latest first sample (the filters settle, as live)."""
    if not series or any(len(s.t_ns) == 0 for s in series):
        return []
    t0 = max(int(s.t_ns[0]) for s in series) + int(p.settle_s * 1e9)
    t1 = min(int(s.t_ns[-1]) for s in series)
    w, step = int(p.window_s * 1e9), int(p.step_s * 1e9)
    return [(a, a + w) for a in range(t0, t1 - w + 1, step)]


def calibrate_session(
    series: list[SensorSeries | None], names: list[str], *, reference: str, p: OfflineParams
) -> SessionCalibration:
    """The whole session's static calibration (module docstring); `series[k]` None: sensor k
    (named `names[k]`) sent nothing. Refused (result.ok False) if no window passes."""
    th = p.thresholds
    present = [s for s in series if s is not None]
    if len(present) < len(series):
        reason, _ = check_bed([None if s is None else s.window(0, 0) for s in series], names,
                              start_ns=0, end_ns=0, th=th)  # fmt: skip
        return SessionCalibration(BedCalibration(False, reason, reference, [], {}), 0, 0, 0, reason)
    runs: list[list[tuple[int, int]]] = []
    first_refusal = None
    passed = 0
    prev_ok = False
    # The gyro figure of the stillness check, once per sample: a window it refuses is skipped
    # without the whole check (most windows of a session are movement).
    gyr = [np.linalg.norm(s.gyr - s.bias, axis=1) for s in present]
    for a, b in candidate_windows(present, p):
        if first_refusal is not None and prev_ok is False:
            lo_hi = [np.searchsorted(s.t_ns, [a, b], side="left") for s in present]
            if any(
                g[i:j].max(initial=0.0) > th.gyr_rad_s for g, (i, j) in zip(gyr, lo_hi, strict=True)
            ):
                continue
        ws = [s.window(a, b) for s in present]
        res = calibrate_bed(ws, names, reference=reference, start_ns=a, end_ns=b, th=th)
        if res.ok:
            passed += 1
            if not prev_ok:
                runs.append([])
            runs[-1].append((a, b))
        elif first_refusal is None:
            first_refusal = res.reason
        prev_ok = res.ok
        if runs and not prev_ok:
            break  # the first run of still windows in the pose is the calibration pose
    if not runs:
        reason = first_refusal or "no window of the session has data from every sensor"
        return SessionCalibration(
            BedCalibration(False, f"no still window in the session: {reason}", reference, [], {}),
            0, 0, passed, first_refusal,
        )  # fmt: skip
    run = runs[0]
    for a, b in ((run[0][0], run[-1][1]), run[0]):
        ws = [s.window(a, b) for s in present]
        res = calibrate_bed(ws, names, reference=reference, start_ns=a, end_ns=b, th=th)
        if res.ok:
            return SessionCalibration(res, a, b, passed, first_refusal)
    raise AssertionError("a passing window was refused on the second check")  # pragma: no cover
