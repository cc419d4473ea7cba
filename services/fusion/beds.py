"""Beds: sessions and static calibrations (docs/calibration.md), per fusion worker.

Every sensor keeps its recent orientation output in a `Ring` (views of a pass's arrays, no
copy). From them `Beds` evaluates calibration windows: on command (`request`: the newest still
window if recent, else the next `duration_s`), and automatically on a grid of session time
(every `AUTO_STEP_NS`, the first still `auto_window_s` after `settle_s`). An accepted
calibration sets the bed's mounts (R_AS), at once or staged from a session time; the pass
reads them per sensor (`BedState.conj`). Data after a pause of `session_idle_s` starts a new
session: the old calibration is dropped, auto-calibration re-armed.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from schemas.messages import CalibrateRequest, Calibration, SessionEvent
from schemas.quat import qconj
from services.fusion.assignment import Assignment, Slot, reference_segment
from services.fusion.calibration import SensorWindow, Thresholds, calibrate_bed
from services.fusion.filters import FilterBank
from services.fusion.imu_filter import ImuFilter
from services.fusion.outputs import CalibrationOut, EventOut, Out
from services.fusion.settings import FusionSettings

MAX_PENDING_CALIBRATIONS = 4  # per bed: more requests while those capture are refused
AUTO_STEP_NS = 250_000_000  # auto-calibration candidate windows end every 250 ms of session time
APPLY_DELAY_S = 0.5  # > the data one pass can carry past a window end (20 ms passes)
AUTO_CATCH_UP = 4.0  # a late tick has the auto-calibration budget of this many intervals at most
log = logging.getLogger("kinestream.fusion")


def conj_bytes(q: np.ndarray) -> bytes:
    """R_AS⁻¹ (w x y z) of a mount R_AS (4,) as float64 bytes: a pass joins one per sensor."""
    return np.ascontiguousarray(qconj(q), dtype=np.float64).tobytes()


class PassOutput:
    """One pass's output of all its sensors, as the pass made it (no copy per sensor): t_ns (N,)
    session ns, quat (N, 4), bias (N, 3); per sensor k of the pass its rows lo[k]:hi[k] of those,
    the session time last[k] of its newest sample, and its raw readings raw[k] (acc, gyr, mag
    (., 3): the pass block's, or the sensor's own arrays) from row raw_row[k] on. A sensor's
    `Ring` keeps (pass output, k) per pass: one object per pass, none per sensor."""

    __slots__ = ("bias", "gyr_max", "hi", "last", "lo", "quat", "raw", "raw_row", "t_ns")

    def __init__(
        self,
        t_ns: np.ndarray,
        quat: np.ndarray,
        bias: np.ndarray,
        lo: list[int],
        hi: list[int],
        last: list[int],
        raw: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
        raw_row: list[int],
    ) -> None:
        self.t_ns, self.quat, self.bias = t_ns, quat, bias
        self.lo, self.hi, self.last, self.raw, self.raw_row = lo, hi, last, raw, raw_row
        # Per sensor: its max |ω - bias| (rad/s), computed the first time a still check needs
        # it (`Ring.moved`), so a moving patient's candidate windows cost a pass each.
        self.gyr_max: list[float | None] = [None] * len(lo)

    def times(self, k: int) -> np.ndarray:
        """Sensor k's session times, ns."""
        return self.t_ns[self.lo[k] : self.hi[k]]

    def values(self, k: int, i: int) -> np.ndarray:
        """Sensor k's rows of quat (i = 1) or bias (2), or of its raw acc, gyr, mag (3, 4, 5)."""
        lo, hi = self.lo[k], self.hi[k]
        if i < 3:
            return (self.quat, self.bias)[i - 1][lo:hi]
        r = self.raw_row[k]
        return self.raw[k][i - 3][r : r + hi - lo]


@dataclass(slots=True)
class Ring:
    """The recent orientation output of one sensor: per pass (oldest first) the pass's output
    `outputs[i]` and the sensor's index `rows[i]` in it (trimmed by session time).

    The pass outputs are the pass's arrays (no copy per sensor and pass); `Beds.trim` bounds
    how long they keep a pass alive."""

    outputs: deque[PassOutput] = field(default_factory=deque)
    rows: deque[int] = field(default_factory=deque)
    last_resync_ns: int = 0  # session time of the newest FLAG_RESYNC sample
    latest_ns: int | None = None

    def add(self, out: PassOutput, k: int, last_ns: int) -> None:
        """Sensor k of a pass's output, its newest sample at session time `last_ns`."""
        if self.latest_ns is not None and last_ns < self.latest_ns - 1_000_000_000:
            self.outputs.clear()  # the session time went back (clock restarted): a new epoch
            self.rows.clear()
        self.outputs.append(out)
        self.rows.append(k)
        self.latest_ns = last_ns  # the newest pass, not the maximum ever seen

    def trim(self, keep_from_ns: int) -> None:
        outputs, rows = self.outputs, self.rows
        while outputs and outputs[0].last[rows[0]] < keep_from_ns:
            outputs.popleft()
            rows.popleft()

    def moved(self, start_ns: int, end_ns: int, limit_rad_s: float) -> bool:
        """Whether a pass's output wholly inside [start_ns, end_ns] turned faster than
        `limit_rad_s` (max |ω - bias|, as `calibration.stillness` computes it per sample): then
        the window's stillness check refuses it ("moved") whatever else it finds. Newest
        first."""
        for i in range(len(self.outputs) - 1, -1, -1):
            o, k = self.outputs[i], self.rows[i]
            last = o.last[k]
            if last < start_ns:
                break
            if last > end_ns or o.t_ns[o.lo[k]] < start_ns:
                continue
            g = o.gyr_max[k]
            if g is None:
                gyr = o.values(k, 4) - o.values(k, 2)
                g = float(np.max(np.linalg.norm(gyr, axis=1))) if len(gyr) else 0.0
                o.gyr_max[k] = g
            if g > limit_rad_s:
                return True
        return False

    def times(self) -> list[np.ndarray]:
        """Session times (ns) of the passes, oldest first."""
        return [o.times(k) for o, k in zip(self.outputs, self.rows, strict=True)]

    def window(self, slot: Slot, start_ns: int, end_ns: int, period_s: float) -> SensorWindow:
        parts = [
            (o, k)
            for o, k in zip(self.outputs, self.rows, strict=True)
            if o.last[k] >= start_ns and o.t_ns[o.lo[k]] <= end_ns
        ]
        if parts:
            t = np.concatenate([o.times(k) for o, k in parts])
            m = (t >= start_ns) & (t <= end_ns)
            quat, bias, acc, gyr, mag = (
                np.concatenate([o.values(k, i) for o, k in parts])[m] for i in (1, 2, 3, 4, 5)
            )
            t = t[m]
        else:
            t = np.zeros(0, dtype=np.int64)
            quat = np.zeros((0, 4))
            acc = gyr = mag = bias = np.zeros((0, 3))
        return SensorWindow(
            slot.unit, slot.sensor, slot.segment, slot.mount, t, quat, acc, gyr, mag, bias, period_s
        )


@dataclass
class Pending:
    """A calibration being captured: window [start, end] session ns, answer by `deadline`."""

    start_ns: int
    end_ns: int
    deadline_ns: int
    trigger: str
    token: Any


@dataclass(slots=True)
class BedState:
    mounts: dict[tuple[str, int], np.ndarray] = field(default_factory=dict)  # calibrated R_AS
    # The same, conjugated (R_AS⁻¹, w x y z), as the segment product wants them (`conj_bytes`).
    conj: dict[tuple[str, int], bytes] = field(default_factory=dict)
    calibration: Calibration | None = None
    session_start_ns: int = 0
    last_data_ns: int | None = None
    auto_armed: bool = True
    auto_refusal_sent: bool = False
    # Auto-calibration windows end on a grid in session time (not when a check happens to
    # run), and an accepted one applies from `window end + APPLY_DELAY_S`, so a replay at any
    # speed calibrates the same samples as the live session did.
    auto_grid_ns: int | None = None
    staged_conj: dict[tuple[str, int], bytes] | None = None
    staged_mounts: dict[tuple[str, int], np.ndarray] | None = None
    staged_from_ns: int = 0
    pending: list[Pending] = field(default_factory=list)


class Beds:
    """The beds of one worker: their state, the sensors' rings, and the calibration timers.

    Produces `CalibrationOut` and `EventOut` into `outbox` (shared with the engine).
    `cpu_clock` (s) measures the timers' auto-calibration budget (a test replaces it)."""

    cpu_clock = staticmethod(time.perf_counter)

    def __init__(self, settings: FusionSettings, bank: FilterBank, outbox: list[Out]) -> None:
        self.settings = settings
        self.site = settings.site
        self.bank = bank
        self.outbox = outbox
        self.th = Thresholds(
            gyr_rad_s=settings.still_gyr_rad_s,
            acc_std=settings.still_acc_std,
            spread_deg=settings.still_spread_deg,
            max_gap_s=settings.max_gap_s,
            max_tilt_deg=settings.max_tilt_deg,
        )
        self.beds: dict[str, BedState] = {}
        self.rings: dict[tuple[str, int], Ring] = {}
        self.assignment: Assignment | None = None
        self.auto = True
        self._next_trim_ns = 0
        self._auto_deadline = 0.0  # this tick's auto-calibration budget ends (cpu_clock, s)
        self._last_tick_clock: float | None = None  # cpu_clock at the previous tick's end, s
        self._auto_evaluated = 0  # windows evaluated in this tick
        self._auto_turn = 0  # the bed (index) whose auto-calibration goes first next tick

    def follow(self, assignment: Assignment, changed: set[str], *, auto: bool) -> None:
        """A new assignment: changed beds start afresh, new beds get a state."""
        self.assignment, self.auto = assignment, auto
        for bid in changed:
            self.beds.pop(bid, None)
        for bid in assignment.beds:
            self.beds.setdefault(bid, BedState(auto_armed=auto))

    def _slots(self, bed_id: str) -> list[Slot]:
        assert self.assignment is not None
        return self.assignment.bed_slots(bed_id)

    # --- sessions ----------------------------------------------------------------------------
    def new_session(self, bed: BedState, now_ns: int) -> None:
        """Data (re)starts after a pause, or a start command: sensors may have been re-strapped,
        so the old calibration is dropped and auto-calibration re-armed."""
        bed.mounts.clear()
        bed.conj.clear()
        bed.staged_conj = bed.staged_mounts = None
        bed.auto_grid_ns = None
        bed.calibration = None
        bed.session_start_ns = now_ns
        bed.auto_armed = self.auto
        bed.auto_refusal_sent = False

    def session_command(self, bed_id: str, action: str, *, now_ns: int) -> None:
        bed = self.beds.get(bed_id)
        if bed is not None and action == "start":
            self.new_session(bed, now_ns)

    def event(self, bed_id: str, kind: str, t_ns: int, detail: str) -> None:
        self.outbox.append(
            EventOut(SessionEvent(site=self.site, bed=bed_id, t_ns=t_ns, kind=kind, detail=detail))
        )

    # --- timers ------------------------------------------------------------------------------
    def tick(self, now_ns: int) -> None:
        """Answer pending calibrations, promote staged ones, try auto-calibration, trim rings.

        Auto-calibration spends at most `auto_calibration_ms_per_tick` of CPU per
        `process_interval_s` since the previous tick ended (one window at least; a window costs
        milliseconds, and a clinic whose beds all hold still at once must not hold up every
        bed's passes), the beds taking turns. A tick that comes late (a busy loop) has the
        budget of the intervals it missed, up to `AUTO_CATCH_UP` of them: a fixed budget per
        tick would let a loaded host's rarer ticks evaluate too few windows before the last
        beds' still poses leave their rings. A bed left waiting keeps its place on the grid and
        its rings, and an accepted window applies from its end + `APPLY_DELAY_S`, so the
        outputs do not depend on a short wait."""
        now_c = self.cpu_clock()
        period_s = self.settings.process_interval_s
        intervals = 1.0
        if self._last_tick_clock is not None:
            intervals = min(max((now_c - self._last_tick_clock) / period_s, 1.0), AUTO_CATCH_UP)
        budget_s = self.settings.auto_calibration_ms_per_tick * 1e-3 * intervals
        self._auto_deadline = now_c + budget_s
        self._auto_evaluated = 0
        items = list(self.beds.items())
        turn = self._auto_turn % len(items) if items else 0
        for i, (bid, bed) in enumerate(items[turn:] + items[:turn]):
            for p in list(bed.pending) if bed.pending else ():
                if self._capture_complete(bid, p) or now_ns >= p.deadline_ns:
                    bed.pending.remove(p)
                    self.apply(
                        bid, bed, self._evaluate(bid, p.start_ns, p.end_ns, p.trigger), p.token
                    )
            if bed.staged_conj is not None:
                self._promote_staged(bid, bed)
            if bed.auto_armed and bed.last_data_ns is not None and bed.auto_grid_ns is not None:
                if not self._auto_budget_left():
                    continue
                self._try_auto(bid, bed)
                if not self._auto_budget_left():  # the next tick starts with the next bed
                    self._auto_turn = (turn + i + 1) % len(items)
        if now_ns >= self._next_trim_ns:
            self._next_trim_ns = now_ns + 500_000_000  # rings hold seconds: twice a second
            self.trim()
        self._last_tick_clock = self.cpu_clock()  # the next tick's intervals: from here

    def trim(self) -> None:
        """Drop the passes from the rings that no calibration window can use any more."""
        assert self.assignment is not None
        oldest_pending = {
            bid: min(p.start_ns for p in b.pending) for bid, b in self.beds.items() if b.pending
        }
        keep_ns = self._keep_ns()
        window_ns = int(self.settings.auto_window_s * 1e9)
        waiting = {
            bid: b.auto_grid_ns - window_ns
            for bid, b in self.beds.items()
            if b.auto_armed and b.auto_grid_ns is not None
        }
        # Session time, not the wall clock: a replayed session's times lie in the past. Per
        # bed: a window holds one bed's sensors, and one sensor's (maybe spoofed) times must
        # not trim another bed's rings.
        slots = [(key, ring, self.assignment.lookup(*key)) for key, ring in self.rings.items()]
        newest: dict[str, int] = {}
        for _, ring, slot in slots:
            if ring.latest_ns is not None and slot is not None:
                newest[slot.bed] = max(newest.get(slot.bed, ring.latest_ns), ring.latest_ns)
        for _, ring, slot in slots:
            if ring.latest_ns is None:
                continue
            # A sensor that stopped keeps nothing older than 2 x keep_s before its bed's newest
            # data: no window can use it (the others' data of then is trimmed), and its passes
            # hold whole pass arrays.
            keep = ring.latest_ns - keep_ns
            if slot is not None:
                keep = max(keep, newest[slot.bed] - 2 * keep_ns)
                if slot.bed in oldest_pending:
                    keep = min(keep, oldest_pending[slot.bed])
                if slot.bed in waiting:  # its next window, not yet evaluated (tick's budget)
                    keep = min(keep, max(waiting[slot.bed], newest[slot.bed] - 2 * keep_ns))
            ring.trim(keep)

    def _auto_budget_left(self) -> bool:
        return not self._auto_evaluated or self.cpu_clock() < self._auto_deadline

    def _keep_ns(self) -> int:
        """How much session time the rings keep (ns): what a candidate window needs."""
        return int(max(self.settings.auto_window_s + self.settings.settle_s, 3.0) * 1e9)

    def _capture_complete(self, bed_id: str, p: Pending) -> bool:
        for slot in self._slots(bed_id):
            ring = self.rings.get((slot.unit, slot.sensor))
            if ring is None or ring.latest_ns is None or ring.latest_ns < p.end_ns:
                return False
        return True

    def _latest_common_ns(self, bed_id: str) -> int | None:
        """The newest session time every sensor of the bed has reached (None: one never sent)."""
        latest = []
        for slot in self._slots(bed_id):
            ring = self.rings.get((slot.unit, slot.sensor))
            if ring is None or ring.latest_ns is None:
                return None
            latest.append(ring.latest_ns)
        return min(latest) if latest else None

    def _promote_staged(self, bed_id: str, bed: BedState) -> None:
        """A staged calibration becomes the bed's once every sensor has passed its start."""
        latest = self._latest_common_ns(bed_id)
        if latest is not None and latest >= bed.staged_from_ns:
            bed.mounts, bed.conj = bed.staged_mounts or {}, bed.staged_conj or {}
            bed.staged_conj = bed.staged_mounts = None

    def _try_auto(self, bed_id: str, bed: BedState) -> None:
        """Evaluate every candidate window (on the session-time grid) the data has reached."""
        latest = self._latest_common_ns(bed_id)
        if latest is None or bed.auto_grid_ns is None:
            return
        # The rings hold no window older than twice `_keep_ns` (what `trim` keeps for a bed
        # whose next window waits on the tick's budget): a grid further behind (the session
        # time jumped forward: a unit's clock, or a spoofed time) skips to what they hold, and
        # one ahead of the data by more than `_keep_ns` (the time went back) follows it. So a
        # jump costs at most `2 * _keep_ns / AUTO_STEP_NS` windows per bed, whatever times
        # arrive, and the tick's budget spreads them.
        keep = self._keep_ns()
        lag = 2 * keep - int(self.settings.auto_window_s * 1e9)
        if latest - bed.auto_grid_ns > lag:
            bed.auto_grid_ns += (latest - lag - bed.auto_grid_ns) // AUTO_STEP_NS * AUTO_STEP_NS
        elif bed.auto_grid_ns - latest > keep:
            bed.auto_grid_ns = latest + int(self.settings.auto_window_s * 1e9)
        while bed.auto_armed and bed.auto_grid_ns <= latest and self._auto_budget_left():
            end = bed.auto_grid_ns
            bed.auto_grid_ns += AUTO_STEP_NS  # type: ignore[operator]
            self._try_auto_window(bed_id, bed, end)  # type: ignore[arg-type]

    def _try_auto_window(self, bed_id: str, bed: BedState, end: int) -> None:
        start = end - int(self.settings.auto_window_s * 1e9)
        settled = max(
            self.rings[(s.unit, s.sensor)].last_resync_ns for s in self._slots(bed_id)
        ) + int(self.settings.settle_s * 1e9)
        if start < settled:
            return
        # A sensor that turned within the window: the full check would refuse it as moved, a
        # refusal auto-calibration keeps to itself, so the window need not be built.
        if any(
            self.rings[(s.unit, s.sensor)].moved(start, end, self.th.gyr_rad_s)
            for s in self._slots(bed_id)
        ):
            return
        self._auto_evaluated += 1
        result = self._evaluate(bed_id, start, end, "auto")
        if result.ok:
            bed.auto_armed = False
            self.apply(bed_id, bed, result, None, from_ns=end + int(APPLY_DELAY_S * 1e9))
        elif not bed.auto_refusal_sent and not (result.reason or "").startswith(
            ("moved", "gaps", "sensor missing")
        ):
            # A still patient but an impossible result (pose/mount): say so once.
            bed.auto_refusal_sent = True
            self.apply(bed_id, bed, result, None)

    # --- calibration -------------------------------------------------------------------------
    def request(self, bed_id: str, req: CalibrateRequest, *, now_ns: int, token: Any) -> None:
        """`kinestream calibrate`: use the newest still window if it ended within `recent_s`,
        else capture the next `duration_s`; the answer goes to the outbox with `token`."""
        bed = self.beds.get(bed_id)
        dur = int(req.duration_s * 1e9)
        refusal = None
        if bed is None:
            refusal = f"unknown bed {bed_id!r} (not in this fusion worker's assignment)"
        elif len(bed.pending) >= MAX_PENDING_CALIBRATIONS:  # a flood of requests: bounded
            refusal = f"{len(bed.pending)} calibrations of this bed are running already"
        if refusal is not None or bed is None:
            msg = Calibration(site=self.site, bed=bed_id, t_ns=now_ns, ok=False, reason=refusal)
            self.outbox.append(CalibrationOut(msg, token))
            return
        end = self._latest_common_ns(bed_id)
        if end is not None and now_ns - end <= self.settings.recent_s * 1e9:
            recent = self._evaluate(bed_id, end - dur, end, "command")
            if recent.ok:
                self.apply(bed_id, bed, recent, token)
                return
        grace = int(1e9)  # for the last samples to arrive
        deadline = now_ns + min(dur + grace, int(max(req.timeout_s - 0.5, 0.5) * 1e9))
        bed.pending.append(Pending(now_ns, now_ns + dur, deadline, "command", token))

    def _evaluate(self, bed_id: str, start: int, end: int, trigger: str) -> Calibration:
        assert self.assignment is not None
        slots = self._slots(bed_id)
        windows: list[SensorWindow | None] = []
        for s in slots:
            ring = self.rings.get((s.unit, s.sensor))
            windows.append(
                None if ring is None else ring.window(s, start, end, self._period(s, ring))
            )
        ref = reference_segment(self.assignment.beds[bed_id])
        res = calibrate_bed(
            windows,
            [f"{s.segment} ({s.unit}/{s.sensor})" for s in slots],
            reference=ref or "",
            start_ns=start,
            end_ns=end,
            th=self.th,
        )
        return Calibration(
            site=self.site,
            bed=bed_id,
            t_ns=end,
            ok=res.ok,
            reason=res.reason,
            trigger=trigger,
            window_start_ns=start,
            window_end_ns=end,
            reference=res.reference,
            sensors=res.sensors,
            heading=self.assignment.beds[bed_id].heading,
        )

    def _period(self, slot: Slot, ring: Ring) -> float:
        s = self.bank.streams.get((slot.unit, slot.sensor))
        if s is not None and isinstance(s.filt, ImuFilter) and s.filt.period_s:
            return s.filt.period_s
        ts = ring.times()
        if ts:
            t = np.concatenate(ts)
            if len(t) > 2:
                return float(np.median(np.diff(t))) * 1e-9
        return 1 / 60

    def restore(self, calibration: Calibration, *, last_data_ns: int) -> bool:
        """Re-apply a calibration saved by a previous process of this session (state.py);
        refused unless every sensor still sits where the calibration says, with that mount."""
        bed = self.beds.get(calibration.bed)
        slots = {(s.unit, s.sensor): s for s in self._slots(calibration.bed)} if bed else {}
        if bed is None or not calibration.ok or len(slots) != len(calibration.sensors):
            return False
        for c in calibration.sensors:
            slot = slots.get((c.unit, c.sensor))
            if slot is None or slot.segment != c.segment:
                return False
            if np.abs(np.abs(np.dot(slot.mount, c.mount_nominal)) - 1.0) > 1e-9:
                return False
        self.apply(calibration.bed, bed, calibration, None)
        bed.last_data_ns = last_data_ns  # the session goes on: its next data is no new session
        return True

    def apply(
        self,
        bed_id: str,
        bed: BedState,
        msg: Calibration,
        token: Any,
        *,
        from_ns: int | None = None,
    ) -> None:
        """Apply an accepted calibration (at once, or staged from session time `from_ns`) and
        put it, accepted or refused, with its event in the outbox."""
        if msg.ok:
            mounts = {
                (s.unit, s.sensor): np.array(s.sensor_to_segment, dtype=np.float64)
                for s in msg.sensors
            }
            conj = {k: conj_bytes(m) for k, m in mounts.items()}
            if from_ns is None:
                bed.mounts, bed.conj = mounts, conj
                bed.staged_conj = bed.staged_mounts = None
            else:
                bed.staged_mounts, bed.staged_conj, bed.staged_from_ns = mounts, conj, from_ns
                # t_ns says from when segments are calibrated; window_end_ns keeps the window.
                msg = msg.model_copy(update={"t_ns": from_ns})
            bed.calibration = msg
            bed.auto_armed = False
            detail = ", ".join(f"{s.segment} {s.correction_deg:.1f}°" for s in msg.sensors)
            self.event(bed_id, "calibrated", msg.t_ns, f"{msg.trigger}: {detail}")
        else:
            self.event(bed_id, "calibration_refused", msg.t_ns, msg.reason or "")
        log.info("bed %s: calibration %s", bed_id, "ok" if msg.ok else f"refused: {msg.reason}")
        self.outbox.append(CalibrationOut(msg, token))
