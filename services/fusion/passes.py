"""The processing pass: every sensor's waiting samples through clock, reorder buffer and filter,
then session times, segment orientations and the output arrays, vectorised over all sensors.

A pass costs per sensor what Python does per (sensor, pass), so the common case is one block
for all sensors: `block.PassBlock` joins the kind-R data of every sensor, the session clock and
the reorder buffer decide on Python scalars, VQF runs on row slices of the block, and `_emit`
computes session times, segment orientations and output arrays for all sensors at once.
Anything else (device data, reordering, reboots, gaps, a filter starting) takes the
per-sensor path (`_run`), which gives the same numbers.
"""

from __future__ import annotations

import logging
from operator import attrgetter
from typing import Any

import numpy as np

from schemas.batches import (
    FLAG_CALIBRATED,
    FLAG_MAG_DIST,
    FLAG_REST,
    IMU,
    ORIENTATION,
    SEGMENT,
    BatchKind,
    concat,
)
from schemas.quat import qmul
from services.fusion.beds import Beds, PassOutput, Ring
from services.fusion.block import PassBlock
from services.fusion.clock import SessionClock
from services.fusion.filters import FilterBank
from services.fusion.imu_filter import Orientations
from services.fusion.intake import Inbox, Part, Route, arrays, finite_rows
from services.fusion.outputs import BatchesOut, Out
from services.fusion.settings import FusionSettings

log = logging.getLogger("kinestream.fusion")
_clock_of = attrgetter("clock")  # Route -> its SessionClock, for map() over a pass's routes
_newest_piece_issued = SessionClock.newest_piece_issued
_records_of = attrgetter("records")  # Part -> its records
# A sensor's output of a pass: its `Orientations`, or k: sensor k of the pass block, whose
# released rows went through VQF as they are (its output in the block's `vqf` columns).
Result = tuple[Route, "Orientations | int"]


def segment_quats(q_es: np.ndarray, q_sa: np.ndarray) -> np.ndarray:
    """R_EA = R_ES * R_AS⁻¹ row by row: q_es (N, 4) sensor -> ENU, q_sa (N, 4) each row's
    R_AS⁻¹ (the conjugated mount, repeated per sample); returns (N, 4) segment -> ENU, w >= 0."""
    q = qmul(q_es, q_sa)
    np.negative(q, out=q, where=q[:, :1] < 0)
    return q


class FusionPass:
    """Runs passes over the inboxes (`run`); owns the filter bank and the units' session clocks.

    `routes` is the engine's current route table (a reboot flushes the unit's other sensors);
    outputs go to `outbox`, session starts and resets to `beds`."""

    def __init__(
        self, settings: FusionSettings, bank: FilterBank, beds: Beds, outbox: list[Out]
    ) -> None:
        self.settings = settings
        self.bank = bank
        self.beds = beds
        self.outbox = outbox
        self.clocks: dict[str, SessionClock] = {}
        self.routes: dict[tuple[str, int], Route] = {}
        self.window_us = int(settings.reorder_window_s * 1e6)  # as the reorder buffers have it
        self.samples_out = 0
        self.block: PassBlock | None = None  # the running pass's (its sensors' results: k)
        # Records with a NaN or infinite value, or a time out of range: dropped before any
        # filter or clock sees them.
        self.nonfinite = 0
        self._nonfinite_warned: set[tuple[str, int]] = set()

    # --- the pass ----------------------------------------------------------------------------
    def run(self, inbox: Inbox, now_ns: int) -> int:
        """One pass over `inbox` (`intake.Intake.take`); returns how many sensors it had."""
        if not inbox:
            return 0
        block, in_block = self._block(inbox)
        if block is not None and not block.finite:
            # Ingest never publishes NaN or infinity, but anyone on the site's bus can, and one
            # such sample would corrupt a filter's state for good: drop those records first.
            self._drop_nonfinite(inbox)
            block, in_block = self._block(inbox)
        self.block = block
        routes_in_block = iter([*in_block, None])  # in inbox order
        nxt = next(routes_in_block)
        k = -1  # the block's sensor of `nxt`
        results: list[Result] = []
        dirty: set[str] = set()  # units whose buffers a reboot flushed: their rows are stale
        for r, parts in inbox.items():
            now = r.arrival
            of_block = r is nxt
            if of_block:
                k += 1
                nxt = next(routes_in_block)
            st, clock = r.stream, r.clock
            if (
                of_block
                and block is not None
                and block.in_order[k]
                and st is not None
                and clock is not None
                and not (dirty and r.unit in dirty)
            ):
                c = clock.observe_row(
                    block.t0[k], block.t_last[k], block.y_min[k], block.t_y_min[k]
                )
                if c is not None:  # not a reboot or a clock jump (`_run` maps those)
                    na, e = block.new[k], block.end[k]
                    if c:
                        clock.observe(block.t[na:e], block.rec["t_host_ns"][na:e], jumped=False)
                    o = st.push_block(block, k, now_ns=now)
                    if o is True:
                        results.append((r, k))
                    elif o is False:  # not the common case after all: the per-sensor push
                        reboots = st.buffer.reboots
                        for o in st.push(block.rec[na:e], now_ns=now):
                            results.append((r, o))
                        if st.buffer.reboots > reboots:
                            self._reset_event(r, now)
                    elif o is not None:
                        results.append((r, o))
                    continue
            arr = arrays(parts)
            i = 0
            while i < len(arr):
                # Consecutive parts of one kind go through together, unless the unit rebooted
                # between them (each epoch must meet its own clock).
                kind = arr[i][0]
                j = i + 1
                while (
                    j < len(arr)
                    and arr[j][0] is kind
                    and int(arr[j][1]["t_us"][0]) >= int(arr[j - 1][1]["t_us"][-1]) - 1_000_000
                ):
                    j += 1
                data = arr[i][1] if j == i + 1 else concat(kind, [a[1] for a in arr[i:j]])
                self._run(r, kind, data, now, results, dirty)
                i = j
        self._emit(results, now_ns)
        self.block = None
        return len(inbox)

    def flush_stale(self, now_ns: int) -> None:
        """Release the buffers of sensors that went silent (`stale_flush_s`)."""
        stale = int(max(self.settings.reorder_window_s, self.settings.stale_flush_s) * 1e9)
        for key, outs in self.bank.flush_stale(now_ns, after_ns=stale).items():
            r = self.routes.get(key)
            if r is not None:
                self._emit([(r, o) for o in outs], now_ns)

    def _reset_event(self, r: Route, now_ns: int) -> None:
        self.beds.event(r.bed_id, "reset", now_ns, f"unit {r.unit} sensor {r.sensor} restarted")

    def _count_nonfinite(self, r: Route, n: int) -> None:
        self.nonfinite += n
        if r.key not in self._nonfinite_warned:  # once per sensor: a flood must not fill the log
            self._nonfinite_warned.add(r.key)
            log.warning(
                "unit %s sensor %s: %d record(s) with NaN, infinity or an impossible time "
                "dropped (not from ingest, which rejects them: another publisher on the site?)",
                r.unit, r.sensor, n,
            )  # fmt: skip

    def _block(self, inbox: Inbox) -> tuple[PassBlock | None, list[Route]]:
        """The common case of every sensor at once: its held and new kind-R samples in one
        block; and the routes in it, in inbox order."""
        chunks: list[Any] = []
        n_held: list[int] = []
        n_new: list[int] = []
        next_seq: list[int] = []
        in_block: list[Route] = []
        for r, parts in inbox.items():
            st = r.stream
            # Can `push_block` take this sensor's data: kind R, its filter running?
            if not parts or st is None or st.kind is not IMU or not st.filt.running:  # type: ignore[union-attr]
                continue
            if len(parts) == 1:
                p = parts[0]
                if p.kind is not IMU:
                    continue
                held = st.buffer
                if held.pending:
                    chunks.append(held.held_records)
                chunks.append(p.records)
                n = p.n
            else:
                # Many parts (a busy pass gathers several ingest bundles): one plain loop.
                n = 0
                for p in parts:
                    if p.kind is not IMU:
                        n = -1
                        break
                    n += p.n
                if n < 0:
                    continue
                held = st.buffer
                if held.pending:
                    chunks.append(held.held_records)
                chunks.extend(map(_records_of, parts))
            n_held.append(held.pending)
            n_new.append(n)
            next_seq.append(held.next_seq)
            in_block.append(r)
        if not in_block:
            return None, in_block
        return PassBlock(chunks, n_held, n_new, next_seq, window_us=self.window_us), in_block

    def _drop_nonfinite(self, inbox: Inbox) -> None:
        """Remove the records with a non-finite value from the inbox's parts; count them."""
        for r, parts in inbox.items():
            kept = []
            for kind, a in arrays(parts):
                ok = finite_rows(kind, a)
                if ok is not None:
                    self._count_nonfinite(r, len(a) - int(ok.sum()))
                    a = a[ok]
                if len(a):
                    kept.append(Part(kind, r.unit, r.sensor_name, a, len(a)))
            parts[:] = kept

    def _run(
        self,
        r: Route,
        kind: BatchKind,
        data: np.ndarray,
        now_ns: int,
        results: list[Result],
        dirty: set[str],
    ) -> None:
        """One sensor's new data through clock and filter; outputs appended to `results`."""
        ok = finite_rows(kind, data)
        if ok is not None:  # see `run`
            self._count_nonfinite(r, len(data) - int(ok.sum()))
            data = data[ok]
            if not len(data):
                return
        unit, sensor = r.unit, r.sensor
        clock = self.clocks.get(unit)
        if clock is None:
            clock = self.clocks[unit] = SessionClock(
                window_s=self.settings.clock_window_s, slew_s=self.settings.clock_slew_s
            )
        jumped = clock.restarts_with(data["t_us"], data["t_host_ns"])
        if jumped:
            # A new clock epoch (reboot): everything of the old one, what this pass produced so
            # far and what the unit's buffers still hold, is mapped with the old clock first.
            dirty.add(unit)
            for key in [k for k in self.bank.streams if k[0] == unit]:
                s = self.routes.get(key)
                if s is not None:
                    results += [(s, o) for o in self.bank.flush(*key)]
            self._emit(results, now_ns)
            results.clear()
        clock.observe(data["t_us"], data["t_host_ns"], jumped=jumped)
        r.clock = clock
        stream = self.bank.streams.get((unit, sensor))
        reboots = stream.buffer.reboots if stream is not None else 0
        r.stream = self.bank.stream((unit, sensor), kind)  # new, or replaced for another kind
        outs = r.stream.push(data, now_ns=now_ns)
        if r.stream.buffer.reboots > reboots:
            self._reset_event(r, now_ns)
        results += [(r, o) for o in outs]

    # --- output ------------------------------------------------------------------------------
    def _emit(self, results: list[Result], now_ns: int) -> None:
        """Session time, ORIENTATION and SEGMENT batches for every sensor of a pass at once.

        One vectorised pass over all sensors' samples (rows gathered from the pass block, clock
        pieces, quaternion products, the structured arrays); per sensor only one loop of
        bookkeeping and C-level transposes (zip, map): the per-sensor numpy call overhead, not
        the arithmetic, dominates small batches.
        """
        if not results:
            return
        routes_t, outs = zip(*results, strict=True)
        routes = list(routes_t)
        if set(map(type, outs)) == {int}:
            cols = self._columns_of_block(routes, outs)
        else:
            cols = self._columns(results)
        sizes, t_us, quat, bias, flags, pieces, srcs, offs, resync = cols
        rep = np.repeat
        sz = np.asarray(sizes)
        ends_a = np.cumsum(sz)
        n = int(ends_a[-1])
        ends = ends_a.tolist()
        starts = (ends_a - sz).tolist()
        # Session time: most sensors map on their clock's newest piece, the rest piece-wise.
        if None in pieces:
            slow = [k for k, p in enumerate(pieces) if p is None]
            pieces = [(0, 0, 0.0) if p is None else p for p in pieces]
        else:
            slow = []
        ps, pn, pr = zip(*pieces, strict=True)
        p_start = np.array(ps, dtype=np.int64)
        p_ns = np.array(pn, dtype=np.int64)
        p_rate = np.array(pr, dtype=np.float64)
        t_ns = rep(p_ns, sz) + np.rint((t_us - rep(p_start, sz)) * rep(p_rate, sz)).astype(np.int64)
        for k in slow:
            a, b = starts[k], ends[k]
            t_ns[a:b] = self.clocks[routes[k].unit].map(t_us[a:b])
        ori = np.empty(n, dtype=ORIENTATION.dtype)
        ori["t_us"] = t_us
        ori["t_ns"] = t_ns
        ori["quat"] = quat
        ori["bias"] = bias
        ori["flags"] = flags
        # One loop per sensor: its mount (calibrated if there is one), calibration ring, and
        # whether its bed's session needs a look (below).
        lasts = t_ns[ends_a - 1].tolist()
        output = PassOutput(t_ns, quat, bias, starts, ends, lasts, srcs, offs)
        conj: list[bytes] = []
        calibrated: list[int] = []  # sensors with a calibrated mount
        staged: list[int] = []  # sensors of beds with a staged calibration
        beds_new: list[int] = []  # sensors of beds whose session starts or has no auto grid
        rings = self.beds.rings
        idle = self.settings.session_idle_s * 1e9
        for k, (r, last) in enumerate(zip(routes, lasts, strict=True)):
            bed = r.bed
            if bed.conj and (m := bed.conj.get(r.key)) is not None:
                conj.append(m)
                calibrated.append(k)
            else:
                conj.append(r.conj)
            if bed.staged_conj is not None:
                staged.append(k)
            # A bed seen at this time already (with its auto grid set) needs nothing more; else
            # the common case, data going on within the session, just notes the time. What
            # starts a session waits for the end of the loop: mounts are read first.
            ld = bed.last_data_ns
            if ld != now_ns or bed.auto_grid_ns is None:
                if ld is None or now_ns - ld > idle or bed.auto_grid_ns is None:
                    beds_new.append(k)
                else:
                    bed.last_data_ns = now_ns
            ring = r.ring
            if ring is None:
                ring = r.ring = rings.setdefault(r.key, Ring())
            ring.add(output, k, last)
        # Segment: R_EA = R_ES * R_AS⁻¹, per sample.
        seg = np.empty(n, dtype=SEGMENT.dtype)
        seg["t_ns"] = t_ns
        q_sa = rep(np.frombuffer(b"".join(conj), dtype=np.float64).reshape(-1, 4), sz, axis=0)
        cal_rows = None
        if calibrated:
            cal = np.zeros(len(routes), dtype=np.uint8)
            cal[calibrated] = FLAG_CALIBRATED
            cal_rows = rep(cal, sz)
        for k in staged:
            r = routes[k]
            st = r.bed.staged_conj
            if st is not None and r.key in st:
                # An auto-calibration staged for a session time: the samples from then on.
                a, b = starts[k], ends[k]
                late = t_ns[a:b] >= r.bed.staged_from_ns
                if late.any():
                    q_sa[a:b][late] = np.frombuffer(st[r.key], dtype=np.float64)
                    if cal_rows is None:
                        cal_rows = np.zeros(n, dtype=np.uint8)
                    cal_rows[a:b][late] = FLAG_CALIBRATED
        seg["quat"] = segment_quats(quat, q_sa)
        seg["flags"] = flags if cal_rows is None else flags | cal_rows
        self.outbox.append(BatchesOut(routes, ori, seg, ends))
        # Sessions: data after a pause starts a new one (per bed, once).
        if beds_new:
            first: dict[int, int] | None = None
            for bed in {routes[k].bed_id: routes[k].bed for k in beds_new}.values():
                if bed.last_data_ns is None or now_ns - bed.last_data_ns > idle:
                    self.beds.new_session(bed, now_ns)
                bed.last_data_ns = now_ns
                if bed.auto_grid_ns is None:  # the first window can end auto_window_s in
                    if first is None:  # each bed's earliest sample of the pass, in one loop
                        first = {}
                        for r, t in zip(routes, t_ns[ends_a - sz].tolist(), strict=True):
                            if t < first.get(id(r.bed), t + 1):
                                first[id(r.bed)] = t
                    bed.auto_grid_ns = first[id(bed)] + int(self.settings.auto_window_s * 1e9)
        for k, at in resync:
            rings[routes[k].key].last_resync_ns = int(t_ns[starts[k] + at])
        self.samples_out += n

    def _columns_of_block(self, routes: list[Route], k_t: tuple[int, ...]) -> tuple:
        """`_columns` when every result is a sensor of the running pass's block: C-level
        transposes (map), one gather, and VQF's outputs joined as bytes (cheaper than
        np.concatenate for a thousand small arrays; the same values)."""
        block = self.block
        assert block is not None
        ks = np.array(k_t)
        a = block.starts[ks]
        sz = block.released_ends[ks] - a
        ends = np.cumsum(sz)
        t_us = block.t[np.arange(int(ends[-1])) + np.repeat(a - (ends - sz), sz)]
        v = block.vqf
        if len(k_t) == len(block):  # every sensor of the block: its columns as they are
            q, bi, rest, mag, flag0 = v.quat, v.bias, v.rest, v.mag_dist, v.flag0
            t0, t1 = block.t_rel0, block.t_rel1
        else:
            q, bi, rest, mag, flag0, t0, t1 = (
                list(map(c.__getitem__, k_t))
                for c in (v.quat, v.bias, v.rest, v.mag_dist, v.flag0, block.t_rel0, block.t_rel1)
            )
        flags = np.frombuffer(b"".join(rest), dtype=np.uint8) * np.uint8(FLAG_REST)
        if self.bank.mode9d:
            flags |= np.frombuffer(b"".join(mag), dtype=np.uint8) * np.uint8(FLAG_MAG_DIST)
        resync: list[tuple[int, int]] = []
        if any(flag0):
            starts = (ends - sz).tolist()
            for k, f in enumerate(flag0):
                if f:
                    flags[starts[k]] |= f
                    resync.append((k, 0))
        src = (block.acc, block.gyr, block.mag)
        return (
            sz,
            t_us,
            np.frombuffer(b"".join(q), dtype=np.float64).reshape(-1, 4),
            np.frombuffer(b"".join(bi), dtype=np.float64).reshape(-1, 3),
            flags,
            list(map(_newest_piece_issued, map(_clock_of, routes), t0, t1)),
            [src] * len(k_t),
            a.tolist(),
            resync,
        )

    def _columns(self, results: list[Result]) -> tuple:
        """Per result: sample counts; the pass's t_us (N,), quat (N, 4), bias (N, 3), flags (N,);
        per result its clock piece (None: map piece-wise), its raw readings (acc, gyr, mag)
        and their row of its first sample; (result, index of its FLAG_RESYNC sample) where
        one has it. Any mix of block sensors and `Orientations` (one lossy sensor makes a pass
        mixed): every result's values as bytes, joined once (no numpy call per result for
        the block's)."""
        m9 = self.bank.mode9d
        t_parts: list[bytes] = []
        q_parts: list[bytes] = []
        b_parts: list[bytes] = []
        rest_parts: list[bytes] = []
        mag_parts: list[bytes] = []
        sizes: list[int] = []
        pieces: list[tuple[int, int, float] | None] = []
        srcs: list[tuple] = []
        offs: list[int] = []
        resync: list[tuple[int, int]] = []
        own_flags: list[tuple[int, np.ndarray]] = []
        first_flags: list[tuple[int, int]] = []
        bl = self.block
        tb = b""  # the block's t_us as bytes, made at its first sensor
        for k, (r, o) in enumerate(results):
            if o.__class__ is int:
                assert bl is not None
                i: int = o  # type: ignore[assignment]
                a, n = bl.start[i], bl.n_rel[i]
                if not tb:
                    tb = bl.t.tobytes()
                t_parts.append(tb[a * 8 : (a + n) * 8])
                v = bl.vqf
                q_parts.append(v.quat[i])
                b_parts.append(v.bias[i])
                rest_parts.append(v.rest[i])
                if m9:
                    mag_parts.append(v.mag_dist[i])
                srcs.append((bl.acc, bl.gyr, bl.mag))
                offs.append(a)
                if v.flag0[i]:
                    first_flags.append((k, v.flag0[i]))
                    resync.append((k, 0))
                t0, t1 = bl.t_rel0[i], bl.t_rel1[i]
            else:
                n = len(o)
                t_parts.append(o.t_us.astype(np.int64, copy=False).tobytes())  # type: ignore[union-attr]
                q_parts.append(np.asarray(o.quat, dtype=np.float64).tobytes())  # type: ignore[union-attr]
                b_parts.append(np.asarray(o.bias, dtype=np.float64).tobytes())  # type: ignore[union-attr]
                z = bytes(n)
                rest_parts.append(z)
                if m9:
                    mag_parts.append(z)
                srcs.append((o.acc, o.gyr, o.mag))  # type: ignore[union-attr]
                offs.append(0)
                own_flags.append((k, o.flags))  # type: ignore[union-attr]
                if o.resync_at >= 0:  # type: ignore[union-attr]
                    resync.append((k, o.resync_at))  # type: ignore[union-attr]
                t0, t1 = int(o.t_us[0]), int(o.t_us[-1])  # type: ignore[union-attr]
            sizes.append(n)
            pieces.append(r.clock.newest_piece_issued(t0, t1))
        flags = np.frombuffer(b"".join(rest_parts), dtype=np.uint8) * np.uint8(FLAG_REST)
        if m9:
            flags |= np.frombuffer(b"".join(mag_parts), dtype=np.uint8) * np.uint8(FLAG_MAG_DIST)
        ends = np.cumsum(sizes).tolist()
        for k, f in own_flags:
            flags[ends[k] - sizes[k] : ends[k]] = f
        for k, f in first_flags:
            flags[ends[k] - sizes[k]] |= f
        return (
            sizes,
            np.frombuffer(b"".join(t_parts), dtype=np.int64),
            np.frombuffer(b"".join(q_parts), dtype=np.float64).reshape(-1, 4),
            np.frombuffer(b"".join(b_parts), dtype=np.float64).reshape(-1, 3),
            flags,
            pieces,
            srcs,
            offs,
            resync,
        )
