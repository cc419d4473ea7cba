"""The fusion pipeline without I/O: batches in, orientation/segment batches and messages out.

`FusionEngine.handle` takes one decoded batch of one (unit, sensor); `tick` runs the timers
(stale reorder buffers, pending calibrations, auto-calibration); `request_calibration` starts a
command; `set_config` swaps the assignment at run time. Everything produced is appended to
`outbox` (drain it with `drain()`), which the Zenoh edge (service.py) publishes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from schemas.batches import FLAG_CALIBRATED, ORIENTATION, SEGMENT, BatchKind
from schemas.config import ClinicConfig
from schemas.messages import CalibrateRequest, Calibration, FusionHealth, SessionEvent
from services.fusion.assignment import Assignment, Slot, reference_segment
from services.fusion.calibration import SensorWindow, Thresholds, calibrate_bed
from services.fusion.clock import SessionClock
from services.fusion.filters import FilterBank, ImuFilter, Orientations, cat_records
from services.fusion.segments import right_conj
from services.fusion.settings import FusionSettings


# --- outputs ---------------------------------------------------------------------------------
@dataclass
class OrientationOut:
    unit: str
    sensor: int
    data: np.ndarray  # schemas.batches.ORIENTATION


@dataclass
class SegmentOut:
    bed: str
    segment: str
    data: np.ndarray  # schemas.batches.SEGMENT


@dataclass
class CalibrationOut:
    msg: Calibration
    token: Any = None  # the request's reply handle (a Zenoh query), None for auto


@dataclass
class EventOut:
    msg: SessionEvent


Out = OrientationOut | SegmentOut | CalibrationOut | EventOut


# --- per-sensor recent data (calibration windows) ---------------------------------------------
@dataclass
class Ring:
    """The recent orientation output of one sensor (chunks, trimmed by session time)."""

    chunks: list[tuple[np.ndarray, Orientations]] = field(default_factory=list)
    last_resync_ns: int = 0  # session time of the newest FLAG_RESYNC sample
    latest_ns: int | None = None

    def add(self, t_ns: np.ndarray, o: Orientations) -> None:
        last = int(t_ns[-1])
        if self.latest_ns is not None and last < self.latest_ns - 1_000_000_000:
            self.chunks.clear()  # the session time went back (clock restarted): a new epoch
        self.chunks.append((t_ns, o))
        if o.resync_at >= 0:
            self.last_resync_ns = int(t_ns[o.resync_at])
        self.latest_ns = last  # the newest chunk, not the maximum ever seen

    def trim(self, keep_from_ns: int) -> None:
        while self.chunks and int(self.chunks[0][0][-1]) < keep_from_ns:
            self.chunks.pop(0)

    def window(self, slot: Slot, start_ns: int, end_ns: int, period_s: float) -> SensorWindow:
        parts = [(t, o) for t, o in self.chunks if t[-1] >= start_ns and t[0] <= end_ns]
        if parts:
            t = np.concatenate([p[0] for p in parts])
            m = (t >= start_ns) & (t <= end_ns)

            def cat(name: str) -> np.ndarray:
                return np.concatenate([getattr(p[1], name) for p in parts])[m]

            t = t[m]
            quat, acc, gyr, mag, bias = (cat(n) for n in ("quat", "acc", "gyr", "mag", "bias"))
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


@dataclass
class BedState:
    mounts: dict[tuple[str, int], np.ndarray] = field(default_factory=dict)  # calibrated R_AS
    calibration: Calibration | None = None
    session_start_ns: int = 0
    last_data_ns: int | None = None
    auto_armed: bool = True
    auto_refusal_sent: bool = False
    next_auto_ns: int = 0
    pending: list[Pending] = field(default_factory=list)


class FusionEngine:
    """One fusion worker's state: filters, clocks, assignment, calibrations (no I/O)."""

    def __init__(self, config: ClinicConfig, settings: FusionSettings) -> None:
        self.settings = settings
        self.site = settings.site
        self.bank = FilterBank(
            mode9d=settings.mode == "9d",
            resync_gap_s=settings.resync_gap_s,
            reorder_window_s=settings.reorder_window_s,
        )
        self.th = Thresholds(
            gyr_rad_s=settings.still_gyr_rad_s,
            acc_std=settings.still_acc_std,
            spread_deg=settings.still_spread_deg,
            max_gap_s=settings.max_gap_s,
            max_tilt_deg=settings.max_tilt_deg,
        )
        self.clocks: dict[str, SessionClock] = {}
        self.rings: dict[tuple[str, int], Ring] = {}
        self.beds: dict[str, BedState] = {}
        self.outbox: list[Out] = []
        self.samples_in = 0
        self.samples_out = 0
        self.unassigned = 0
        self.decode_errors = 0
        self._inbox: dict[tuple[str, int], list[tuple[BatchKind, np.ndarray]]] = {}
        self._arrival: dict[tuple[str, int], int] = {}
        self._next_trim_ns = 0
        self._apply_config(config)

    # --- configuration ---------------------------------------------------------------------------
    @property
    def auto(self) -> bool:
        s = self.settings.auto_calibrate
        return self.config.auto_calibrate if s is None else s

    def _apply_config(self, config: ClinicConfig) -> set[str]:
        new = Assignment(config, workers=self.settings.workers, worker=self.settings.worker)
        old = getattr(self, "assignment", None)
        changed = set(new.beds) if old is None else old.diff(new)
        self.config = config
        self.assignment = new
        for bid in changed:
            self.beds.pop(bid, None)
        for bid in new.beds:
            self.beds.setdefault(bid, BedState(auto_armed=self.auto))
        return changed

    def set_config(self, config: ClinicConfig, *, now_ns: int) -> set[str]:
        """Replace the assignment at run time; returns the bed ids whose setup changed (their
        calibration is dropped: segments go back to the nominal mounts until recalibrated)."""
        if config.site != self.site:
            raise ValueError(f"configuration is for site {config.site!r}, this is {self.site!r}")
        changed = self._apply_config(config)
        for bid in sorted(changed):
            if bid in self.assignment.beds:
                self._event(bid, "assignment", now_ns, "sensor assignment changed")
        return changed

    # --- data ------------------------------------------------------------------------------------
    def handle(
        self, unit: str, sensor: int, kind: BatchKind, data: np.ndarray, *, now_ns: int
    ) -> None:
        """One batch of one sensor (IMU, DEVICE_QUAT or DEVICE_EULER), host time `now_ns`.

        Cheap: the batch waits in the sensor's inbox until `process`, which runs every sensor's
        pipeline once per call on everything that arrived (fewer, larger VQF batches under load).
        """
        key = (unit, sensor)
        if key not in self.assignment.slots:
            self.unassigned += len(data)
            return
        if len(data) == 0:
            return
        self.samples_in += len(data)
        box = self._inbox.get(key)
        if box is None:
            self._inbox[key] = [(kind, data)]
        else:
            box.append((kind, data))
        self._arrival[key] = now_ns

    def process(self, now_ns: int) -> None:
        """Run the pipeline of every sensor with data waiting (see `handle`)."""
        inbox, self._inbox = self._inbox, {}
        results: list[tuple[Slot, Orientations]] = []
        for key, parts in inbox.items():
            slot = self.assignment.slots.get(key)
            if slot is None:  # unassigned meanwhile
                self.unassigned += sum(len(p[1]) for p in parts)
                continue
            arrival = self._arrival.get(key, now_ns)
            i = 0
            while i < len(parts):
                # Consecutive parts of one kind go through together, unless the unit rebooted
                # between them (each epoch must meet its own clock).
                kind = parts[i][0]
                j = i + 1
                while (
                    j < len(parts)
                    and parts[j][0] is kind
                    and int(parts[j][1]["t_us"][0]) >= int(parts[j - 1][1]["t_us"][-1]) - 1_000_000
                ):
                    j += 1
                data = cat_records([p[1] for p in parts[i:j]])
                self._run(slot, kind, data, arrival, results)
                i = j
        self._emit_all(results, now_ns)

    def _run(
        self,
        slot: Slot,
        kind: BatchKind,
        data: np.ndarray,
        now_ns: int,
        results: list[tuple[Slot, Orientations]],
    ) -> None:
        """One sensor's new data through clock and filter; outputs appended to `results`."""
        unit, sensor = slot.unit, slot.sensor
        clock = self.clocks.get(unit)
        if clock is None:
            clock = self.clocks[unit] = SessionClock(
                window_s=self.settings.clock_window_s, slew_s=self.settings.clock_slew_s
            )
        jumped = clock.restarts_with(data["t_us"], data["t_host_ns"])
        if jumped:
            # A new clock epoch (reboot): everything of the old one, what this pass produced so
            # far and what the unit's buffers still hold, is mapped with the old clock first.
            for key in [k for k in self.bank.streams if k[0] == unit]:
                s = self.assignment.slots.get(key)
                if s is not None:
                    results += [(s, o) for o in self.bank.flush(*key)]
            self._emit_all(results, now_ns)
            results.clear()
        clock.observe(data["t_us"], data["t_host_ns"], jumped=jumped)
        stream = self.bank.streams.get((unit, sensor))
        reboots = stream.buffer.reboots if stream is not None else 0
        outs = self.bank.push(unit, sensor, kind, data, now_ns=now_ns)
        if self.bank.streams[(unit, sensor)].buffer.reboots > reboots:
            self._event(slot.bed, "reset", now_ns, f"unit {unit} sensor {sensor} restarted")
        results += [(slot, o) for o in outs]

    def _emit_all(self, results: list[tuple[Slot, Orientations]], now_ns: int) -> None:
        """Session time, ORIENTATION and SEGMENT batches for every sensor of a pass at once.

        One vectorised pass over all sensors' samples (clock pieces, quaternion products and
        the structured arrays), then per sensor only slicing: the per-sensor numpy call
        overhead, not the arithmetic, dominates small batches.
        """
        if not results:
            return
        sizes = [len(o) for _, o in results]
        n = sum(sizes)
        t_us = np.concatenate([o.t_us for _, o in results]).astype(np.int64, copy=False)
        quat = np.concatenate([o.quat for _, o in results])
        flags = np.concatenate([o.flags for _, o in results])
        # Session time: most sensors map on their clock's newest piece (Python scalars here).
        p_start, p_ns, p_rate = [], [], []
        slow: list[int] = []
        mounts: list[np.ndarray] = []
        calibrated: list[bool] = []
        for k, (slot, o) in enumerate(results):
            clock = self.clocks[slot.unit]
            piece = clock.newest_piece(int(o.t_us[0]))
            if piece is None:
                slow.append(k)
                piece = (0, 0, 0.0)
            else:
                clock.issue(int(o.t_us[-1]))
            p_start.append(piece[0])
            p_ns.append(piece[1])
            p_rate.append(piece[2])
            bed = self.beds[slot.bed]
            cal = bed.mounts.get((slot.unit, slot.sensor))
            mounts.append(slot.mount if cal is None else cal)
            calibrated.append(cal is not None)
        rep = np.repeat
        sz = np.asarray(sizes)
        t_ns = rep(np.asarray(p_ns, dtype=np.int64), sz) + np.rint(
            (t_us - rep(np.asarray(p_start, dtype=np.int64), sz)) * rep(np.asarray(p_rate), sz)
        ).astype(np.int64)
        ends = np.cumsum(sizes).tolist()
        starts = [e - z for e, z in zip(ends, sizes, strict=True)]
        for k in slow:
            slot, o = results[k]
            t_ns[starts[k] : ends[k]] = self.clocks[slot.unit].map(o.t_us)
        ori = np.empty(n, dtype=ORIENTATION.dtype)
        ori["t_us"] = t_us
        ori["t_ns"] = t_ns
        ori["quat"] = quat
        ori["bias"] = np.concatenate([o.bias for _, o in results])
        ori["flags"] = flags
        # Segment: R_EA = R_ES * R_AS⁻¹, one batched 4x4 product per sample.
        right = np.stack([right_conj(m) for m in mounts])  # (R, 4, 4)
        q_ea = np.matmul(quat[:, None, :], rep(right, sz, axis=0))[:, 0, :]
        np.negative(q_ea, out=q_ea, where=q_ea[:, :1] < 0)
        seg = np.empty(n, dtype=SEGMENT.dtype)
        seg["t_ns"] = t_ns
        seg["quat"] = q_ea
        seg["flags"] = flags | rep(np.where(calibrated, FLAG_CALIBRATED, 0).astype(np.uint8), sz)
        out = self.outbox
        for k, (slot, o) in enumerate(results):
            a, b = starts[k], ends[k]
            out.append(OrientationOut(slot.unit, slot.sensor, ori[a:b]))
            out.append(SegmentOut(slot.bed, slot.segment, seg[a:b]))
            self._touch(slot.bed, self.beds[slot.bed], now_ns)
            key = (slot.unit, slot.sensor)
            ring = self.rings.get(key)
            if ring is None:
                ring = self.rings[key] = Ring()
            ring.add(t_ns[a:b], o)
        self.samples_out += n

    def _touch(self, bed_id: str, bed: BedState, now_ns: int) -> None:
        idle = self.settings.session_idle_s * 1e9
        if bed.last_data_ns is None or now_ns - bed.last_data_ns > idle:
            self._new_session(bed_id, bed, now_ns)
        bed.last_data_ns = now_ns

    def _new_session(self, bed_id: str, bed: BedState, now_ns: int) -> None:
        """Data (re)starts after a pause, or a start command: sensors may have been re-strapped,
        so the old calibration is dropped and auto-calibration re-armed."""
        bed.mounts.clear()
        bed.calibration = None
        bed.session_start_ns = now_ns
        bed.auto_armed = self.auto
        bed.auto_refusal_sent = False

    def session_command(self, bed_id: str, action: str, *, now_ns: int) -> None:
        bed = self.beds.get(bed_id)
        if bed is not None and action == "start":
            self._new_session(bed_id, bed, now_ns)

    # --- timers ----------------------------------------------------------------------------------
    def tick(self, now_ns: int) -> None:
        """Process the inboxes, flush stale reorder buffers, answer pending calibrations, try
        auto-calibration."""
        self.process(now_ns)
        stale = int(max(self.settings.reorder_window_s, self.settings.stale_flush_s) * 1e9)
        for (unit, sensor), outs in self.bank.flush_stale(now_ns, after_ns=stale).items():
            slot = self.assignment.lookup(unit, sensor)
            if slot is not None:
                self._emit_all([(slot, o) for o in outs], now_ns)
        for bid, bed in self.beds.items():
            for p in list(bed.pending):
                if self._capture_complete(bid, p) or now_ns >= p.deadline_ns:
                    bed.pending.remove(p)
                    self._finish(bid, bed, p.start_ns, p.end_ns, p.trigger, p.token, now_ns)
            if bed.auto_armed and bed.last_data_ns is not None and now_ns >= bed.next_auto_ns:
                bed.next_auto_ns = now_ns + 250_000_000  # 4 checks/s are plenty
                self._try_auto(bid, bed, now_ns)
        if now_ns >= self._next_trim_ns:
            self._next_trim_ns = now_ns + 500_000_000  # rings hold seconds: twice a second
            self._trim(now_ns)

    def _trim(self, now_ns: int) -> None:
        keep_s = max(self.settings.auto_window_s + self.settings.settle_s, 3.0)
        oldest_pending = {
            bid: min(p.start_ns for p in b.pending) for bid, b in self.beds.items() if b.pending
        }
        for key, ring in self.rings.items():
            if ring.latest_ns is None:
                continue
            keep = ring.latest_ns - int(keep_s * 1e9)
            slot = self.assignment.lookup(*key)
            if slot is not None and slot.bed in oldest_pending:
                keep = min(keep, oldest_pending[slot.bed])
            ring.trim(keep)

    def _capture_complete(self, bed_id: str, p: Pending) -> bool:
        for slot in self.assignment.bed_slots(bed_id):
            ring = self.rings.get((slot.unit, slot.sensor))
            if ring is None or ring.latest_ns is None or ring.latest_ns < p.end_ns:
                return False
        return True

    def _latest_common_ns(self, bed_id: str) -> int | None:
        """The newest session time every sensor of the bed has reached (None: one never sent)."""
        latest = []
        for slot in self.assignment.bed_slots(bed_id):
            ring = self.rings.get((slot.unit, slot.sensor))
            if ring is None or ring.latest_ns is None:
                return None
            latest.append(ring.latest_ns)
        return min(latest) if latest else None

    def _try_auto(self, bed_id: str, bed: BedState, now_ns: int) -> None:
        end = self._latest_common_ns(bed_id)
        if end is None:
            return
        start = end - int(self.settings.auto_window_s * 1e9)
        settled = max(
            self.rings[(s.unit, s.sensor)].last_resync_ns for s in self.assignment.bed_slots(bed_id)
        ) + int(self.settings.settle_s * 1e9)
        if start < settled:
            return
        result = self._evaluate(bed_id, start, end, "auto", now_ns)
        if result.ok:
            bed.auto_armed = False
            self._publish(bed_id, bed, result, None)
        elif not bed.auto_refusal_sent and not (result.reason or "").startswith(
            ("moved", "gaps", "sensor missing")
        ):
            # A still patient but an impossible result (pose/mount): say so once.
            bed.auto_refusal_sent = True
            self._publish(bed_id, bed, result, None)

    # --- calibration ------------------------------------------------------------------------------
    def request_calibration(
        self, bed_id: str, req: CalibrateRequest, *, now_ns: int, token: Any = None
    ) -> None:
        """`kinestream calibrate`: use the newest still window if it ended within `recent_s`,
        else capture the next `duration_s`; the answer goes to the outbox with `token`."""
        bed = self.beds.get(bed_id)
        dur = int(req.duration_s * 1e9)
        if bed is None:
            msg = Calibration(
                site=self.site,
                bed=bed_id,
                t_ns=now_ns,
                ok=False,
                reason=f"unknown bed {bed_id!r} (not in this fusion worker's assignment)",
            )
            self.outbox.append(CalibrationOut(msg, token))
            return
        end = self._latest_common_ns(bed_id)
        if end is not None and now_ns - end <= self.settings.recent_s * 1e9:
            recent = self._evaluate(bed_id, end - dur, end, "command", now_ns)
            if recent.ok:
                self._publish(bed_id, bed, recent, token)
                return
        grace = int(1e9)  # for the last samples to arrive
        deadline = now_ns + min(dur + grace, int(max(req.timeout_s - 0.5, 0.5) * 1e9))
        bed.pending.append(Pending(now_ns, now_ns + dur, deadline, "command", token))

    def _finish(
        self, bed_id: str, bed: BedState, start: int, end: int, trigger: str, token: Any, now: int
    ) -> None:
        self._publish(bed_id, bed, self._evaluate(bed_id, start, end, trigger, now), token)

    def _evaluate(self, bed_id: str, start: int, end: int, trigger: str, now: int) -> Calibration:
        slots = self.assignment.bed_slots(bed_id)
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
        )

    def _period(self, slot: Slot, ring: Ring) -> float:
        s = self.bank.streams.get((slot.unit, slot.sensor))
        if s is not None and isinstance(s.filt, ImuFilter) and s.filt.period_s:
            return s.filt.period_s
        ts = [t for t, _ in ring.chunks]
        if ts:
            t = np.concatenate(ts)
            if len(t) > 2:
                return float(np.median(np.diff(t))) * 1e-9
        return 1 / 60

    def _publish(self, bed_id: str, bed: BedState, msg: Calibration, token: Any) -> None:
        if msg.ok:
            bed.mounts = {
                (s.unit, s.sensor): np.array(s.sensor_to_segment, dtype=np.float64)
                for s in msg.sensors
            }
            bed.calibration = msg
            bed.auto_armed = False
            detail = ", ".join(f"{s.segment} {s.correction_deg:.1f}°" for s in msg.sensors)
            self._event(bed_id, "calibrated", msg.t_ns, f"{msg.trigger}: {detail}")
        else:
            self._event(bed_id, "calibration_refused", msg.t_ns, msg.reason or "")
        self.outbox.append(CalibrationOut(msg, token))

    def _event(self, bed_id: str, kind: str, t_ns: int, detail: str) -> None:
        self.outbox.append(
            EventOut(SessionEvent(site=self.site, bed=bed_id, t_ns=t_ns, kind=kind, detail=detail))
        )

    # --- output -----------------------------------------------------------------------------
    def drain(self) -> list[Out]:
        out, self.outbox = self.outbox, []
        return out

    def health(self, now_ns: int) -> FusionHealth:
        c = self.bank.counters()
        return FusionHealth(
            site=self.site,
            instance=self.settings.instance,
            t_ns=now_ns,
            samples_in=self.samples_in,
            samples_out=self.samples_out,
            unassigned=self.unassigned,
            resyncs=c["resyncs"],
            resets=c["resets"],
            late_dropped=c["late_dropped"],
            decode_errors=self.decode_errors,
            sensors=len(self.bank.streams),
        )
