"""Per-sensor `seq` accounting, pure: received, lost, duplicate, late, reboots and resyncs.

The datasheet's `seq` counts every record of a (unit, sensor) (status records included) and
wraps at 2^32. A tracker keeps, per epoch (power cycle), the first and newest position on an
unwrapped axis and a ring of the last `window` positions seen with their `t_us`, so that

    lost = (newest - origin + 1) - distinct records received          (exact at any time)

- forward by 1..2^31-1 with `t_us` not going back: normal; a gap of k counts k-1 lost;
- ... unless the gap is more records than the unit can have sent in the time that passed
  (`max_gap`): that is not loss but a resync (a spoofed or corrupted seq, a firmware jump): a
  new epoch starts there, so one bad record cannot add millions to `lost`. The time that
  passed is the unit's (`t_us`), but never more than the host's between the two records'
  receipts (`t_host_ns`, plus 1 % drift and 1 s of slack: `claimable_us`): a unit clock cannot
  run faster than real time, so a spoofed `t_us` cannot explain a spoofed `seq` jump;
- a position seen in the window with the same `t_us`: duplicate (dropped, not published);
- behind the newest, not seen, within the window, and its `t_us` fits between its seen
  neighbours: late (published; un-counted from lost, or extends the epoch backwards);
- anything else (forward with `t_us` going back, a seen position with another `t_us`, behind
  by `window` or more, a `t_us` that does not fit): the unit restarted: a reboot, new epoch.

Records are processed in arrival order. `TrackerSet` holds every sensor's state in shared
arrays and accounts a whole drain at once: each sensor whose records in the drain all step
plainly forward from its newest (the normal case) is updated in a few numpy operations for
all such sensors together; only the others go record by record (`SeqTracker`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from schemas.messages import SensorCounters
from services.ingest.protocol import IngestError, Parsed

SEQ_MOD = 2**32
HALF = 2**31
EMPTY = np.iinfo(np.int64).min
DEFAULT_WINDOW = 1024  # records (8.5 s at 120 Hz): reordering and duplicates are recognised within
# A forward gap is loss only if the missing records fit in the time that passed: at most one
# record per GAP_US_PER_RECORD µs (the datasheet's fastest rate is 120 Hz, 8,333 µs; 1 ms leaves
# room for status records, which share the counter, and for clock jitter), plus GAP_SLACK.
GAP_US_PER_RECORD = 1_000
GAP_SLACK = 64
# The unit time a step may claim is bounded by the host time between the two records' receipts:
# plus 1/HOST_DRIFT (a unit clock running fast) and HOST_SLACK_US (delivery delay of the earlier
# record, which may have arrived late).
HOST_DRIFT = 100
HOST_SLACK_US = 1_000_000

_COUNTS = ("received", "lost", "duplicate", "late", "reboots", "resyncs")
_KIND_CODE = {"R": 0, "Q": 1, "E": 2}
_KIND_NAME = ("R", "Q", "E")


def max_gap(dt_us: int) -> int:
    """The largest forward seq step that `dt_us` µs between two records can explain."""
    return max(dt_us, 0) // GAP_US_PER_RECORD + GAP_SLACK


def claimable_us(dt_us: int, dh_ns: int) -> int:
    """The unit time `dt_us` between two records, but at most the host time `dh_ns` between
    their receipts allows (`max_gap` of it bounds a forward step)."""
    h = max(dh_ns, 0) // 1000
    return min(dt_us, h + h // HOST_DRIFT + HOST_SLACK_US)


def _claimable(dt: np.ndarray, dh: np.ndarray) -> np.ndarray:
    """`claimable_us` of arrays."""
    h = np.maximum(dh, 0) // 1000
    return np.minimum(dt, h + h // HOST_DRIFT + HOST_SLACK_US)


@dataclass
class Counts:
    received: int = 0  # distinct records accepted (late ones included)
    lost: int = 0
    duplicate: int = 0
    late: int = 0
    reboots: int = 0
    resyncs: int = 0  # forward jumps too large to be loss: a new epoch, nothing counted lost
    last_t_us: int = 0


class _Store:
    """The state of up to `capacity` trackers (rows), grown on demand. Scalars live in Python
    lists (a drain touches a few rows: list indexing is cheaper than numpy's), the rings of
    `window` positions in 2-D arrays (written in bulk)."""

    def __init__(self, *, window: int, capacity: int) -> None:
        self.window = window
        self.capacity = 0
        self.newest: list[int] = []  # unwrapped positions
        self.newest_t: list[int] = []
        self.newest_h: list[int] = []  # the newest record's host receive time, ns
        self.origin: list[int] = []
        self.origin_t: list[int] = []
        self.started: list[bool] = []
        self.counts: list[list[int]] = []  # row -> [received, lost, ...] (_COUNTS)
        self.ring_pos = np.zeros((0, window), dtype=np.int64)
        self.ring_t = np.zeros((0, window), dtype=np.int64)
        # The records of earlier epochs (their ring when the epoch ended), in slots of their wire
        # seq % window: a record equal to one of them (seq and t_us) is a duplicate in whatever
        # epoch it lands (a spoofed record starts a new epoch: replays of the records before it
        # are no news). Written only when an epoch ends, never on the hot path.
        self.wire_pos = np.zeros((0, window), dtype=np.int64)  # unwrapped; wire seq = pos % 2^32
        self.wire_t = np.zeros((0, window), dtype=np.int64)
        self.grow(capacity)

    def grow(self, capacity: int) -> None:
        extra = capacity - self.capacity
        if extra <= 0:
            return
        for name in ("newest", "newest_t", "newest_h", "origin", "origin_t"):
            getattr(self, name).extend([0] * extra)
        self.started.extend([False] * extra)
        self.counts.extend([0] * len(_COUNTS) for _ in range(extra))
        self.ring_pos = np.concatenate(
            [self.ring_pos, np.full((extra, self.window), EMPTY, dtype=np.int64)]
        )
        self.ring_t = np.concatenate([self.ring_t, np.zeros((extra, self.window), np.int64)])
        self.wire_pos = np.concatenate(
            [self.wire_pos, np.full((extra, self.window), EMPTY, dtype=np.int64)]
        )
        self.wire_t = np.concatenate([self.wire_t, np.zeros((extra, self.window), np.int64)])
        self.capacity = capacity

    def reset(self, row: int) -> None:
        self.newest[row] = self.newest_t[row] = self.origin[row] = self.origin_t[row] = 0
        self.newest_h[row] = 0
        self.started[row] = False
        self.counts[row] = [0] * len(_COUNTS)
        self.ring_pos[row] = EMPTY
        self.wire_pos[row] = EMPTY

    def end_epoch(self, row: int) -> None:
        """Keep the ring of an epoch that ends in the earlier epochs' memory, then clear it."""
        ring = self.ring_pos[row]
        seen = ring != EMPTY
        if seen.any():
            pos = ring[seen]
            slots = (pos % SEQ_MOD) % self.window
            self.wire_pos[row, slots] = pos
            self.wire_t[row, slots] = self.ring_t[row][seen]
        ring.fill(EMPTY)

    def snapshot(self, row: int) -> Counts:
        return Counts(*self.counts[row], last_t_us=self.newest_t[row])


class SeqTracker:
    """Sequence accounting of one (unit, sensor) stream; `window` records of memory.

    Standalone it owns its state; `TrackerSet` makes one per sensor over row `row` of its
    shared store (for the records its vectorised path does not take)."""

    def __init__(
        self, *, window: int = DEFAULT_WINDOW, store: _Store | None = None, row: int = 0
    ) -> None:
        if window < 1:
            raise IngestError("window must be >= 1")
        self.window = window
        self._store = store if store is not None else _Store(window=window, capacity=1)
        self._row = row

    @property
    def counts(self) -> Counts:
        """A snapshot of the counters."""
        return self._store.snapshot(self._row)

    # --- state ------------------------------------------------------------------------------
    def _load(self) -> None:
        st, r = self._store, self._row
        self._started = st.started[r]
        self._origin, self._newest = st.origin[r], st.newest[r]
        self._origin_t, self._newest_t = st.origin_t[r], st.newest_t[r]
        self._newest_h = st.newest_h[r]
        self._c = dict(zip(_COUNTS, st.counts[r], strict=True))
        self._ring_pos, self._ring_t = st.ring_pos[r], st.ring_t[r]  # views
        self._wire_pos, self._wire_t = st.wire_pos[r], st.wire_t[r]

    def _save(self) -> None:
        st, r = self._store, self._row
        st.started[r] = self._started
        st.origin[r], st.newest[r] = self._origin, self._newest
        st.origin_t[r], st.newest_t[r] = self._origin_t, self._newest_t
        st.newest_h[r] = self._newest_h
        st.counts[r] = [self._c[k] for k in _COUNTS]

    def _new_epoch(self, seq: int, t_us: int, h: int) -> None:
        self._origin = self._newest = seq  # unwrapped positions; epoch starts at the wire seq
        self._origin_t = self._newest_t = t_us
        self._newest_h = h
        self._store.end_epoch(self._row)

    def _mark(self, pos: int, t_us: int) -> None:
        slot = pos % self.window
        self._ring_pos[slot] = pos
        self._ring_t[slot] = t_us

    # --- public -----------------------------------------------------------------------------
    def update(
        self, seq: np.ndarray, t_us: np.ndarray, t_host_ns: np.ndarray | None = None
    ) -> np.ndarray:
        """Account records in arrival order; `seq` (N,) 0..2^32-1, `t_us` (N,) µs (< 2^53),
        `t_host_ns` (N,) their host receive times (None: as if the host clock ran with the
        unit's, i.e. no host bound on the time a step may claim).

        Returns keep (N,) bool: False for duplicates (not to be published).
        """
        s = np.asarray(seq, dtype=np.int64)
        t = np.asarray(t_us, dtype=np.int64)
        h = t * 1000 if t_host_ns is None else np.asarray(t_host_ns, dtype=np.int64)
        n = len(s)
        keep = np.ones(n, dtype=bool)
        if n == 0:
            return keep
        self._load()
        # Pairs (j-1, j) that are a plain step forward: seq +1..max_gap, t_us not going back.
        step = (s[1:] - s[:-1]) % SEQ_MOD
        dt = t[1:] - t[:-1]
        plain = (step >= 1) & (step < HALF) & (dt >= 0)
        plain &= step <= _claimable(dt, h[1:] - h[:-1]) // GAP_US_PER_RECORD + GAP_SLACK
        breaks = np.flatnonzero(~plain) + 1  # records that start a new run
        i = 0
        while i < n:
            keep[i] = self._one(int(s[i]), int(t[i]), int(h[i]))
            i += 1
            # If record i-1 became the newest, the plain run after it needs no scalar checks.
            if (
                i < n
                and self._newest % SEQ_MOD == s[i - 1]
                and self._newest_t == t[i - 1]
                and self._newest_h == h[i - 1]
            ):
                b = int(np.searchsorted(breaks, i))  # the first break at or after i ends it
                k = int(breaks[b]) if b < len(breaks) else n
                if k > i:
                    self._run(step[i - 1 : k - 1], t[i:k], h[k - 1])
                    i = k
        self._save()
        return keep

    def _run(self, steps: np.ndarray, t: np.ndarray, h_last: int) -> None:
        """Records that each step plainly forward of the previous one (vectorised); `h_last`
        the last one's host time."""
        pos = self._newest + np.cumsum(steps)
        n = len(pos)
        self._c["received"] += n
        self._c["lost"] += int(pos[-1] - self._newest) - n
        self._newest = int(pos[-1])
        self._newest_t = int(t[-1])
        self._newest_h = int(h_last)
        tail = slice(max(0, n - self.window), n)  # distinct slots: the last `window` only
        slots = pos[tail] % self.window
        self._ring_pos[slots] = pos[tail]
        self._ring_t[slots] = t[tail]

    def _one(self, seq: int, t: int, h: int) -> bool:
        c = self._c
        if not self._started:
            self._started = True
            self._new_epoch(seq, t, h)
            self._mark(seq, t)
            c["received"] += 1
            return True
        d = (seq - self._newest) % SEQ_MOD
        gap = max_gap(claimable_us(t - self._newest_t, h - self._newest_h))
        plain = 0 < d < HALF and t >= self._newest_t and d <= gap
        if not plain:
            slot = seq % self.window
            wp = int(self._wire_pos[slot])
            if wp != EMPTY and wp % SEQ_MOD == seq and self._wire_t[slot] == t:
                c["duplicate"] += 1  # seen in an earlier epoch
                return False
        if 0 < d < HALF:
            if t < self._newest_t:
                return self._restart(seq, t, h, "reboots")
            if d > gap:
                return self._restart(seq, t, h, "resyncs")
            c["received"] += 1
            c["lost"] += d - 1
            self._newest += d
            self._newest_t, self._newest_h = t, h
            self._mark(self._newest, t)
            return True
        back = (SEQ_MOD - d) % SEQ_MOD
        if back >= self.window:
            return self._restart(seq, t, h, "reboots")
        pos = self._newest - back
        slot = pos % self.window
        if self._ring_pos[slot] == pos:
            if self._ring_t[slot] == t:
                c["duplicate"] += 1
                return False
            return self._restart(seq, t, h, "reboots")
        if not self._fits(pos, t):
            return self._restart(seq, t, h, "reboots")
        c["received"] += 1
        c["late"] += 1
        if pos > self._origin:
            c["lost"] -= 1
        else:
            c["lost"] += self._origin - pos - 1
            self._origin, self._origin_t = pos, t
        self._mark(pos, t)
        return True

    def _fits(self, pos: int, t: int) -> bool:
        """Whether `t` lies between the times of the nearest seen positions around `pos`."""
        hi = pos + 1
        while self._ring_pos[hi % self.window] != hi:
            hi += 1  # terminates: the newest is always in the ring
        t_hi = int(self._ring_t[hi % self.window])
        if t > t_hi:
            return False
        lo = pos - 1
        floor = max(self._origin, self._newest - self.window + 1)
        while lo >= floor and self._ring_pos[lo % self.window] != lo:
            lo -= 1
        if lo >= floor:
            return int(self._ring_t[lo % self.window]) <= t
        # Before the first seen record of the epoch: only the sample period can tell a late
        # record from a restart. Allow up to twice the mean period per step, plus 1 ms.
        span = self._newest - self._origin
        if span <= 0:
            return True
        period = (self._newest_t - self._origin_t) / span
        return t_hi - t <= 2.0 * period * (hi - pos) + 1000

    def _restart(self, seq: int, t: int, h: int, why: str) -> bool:
        """A reboot or a resync: the record is published and a new epoch starts at it."""
        self._c[why] += 1
        self._c["received"] += 1
        self._new_epoch(seq, t, h)
        self._mark(seq, t)
        return True


LIMIT_REASON = "sensor_limit"  # rejection reason: a new sensor beyond `max_sensors`
UNIT_REASON = "unit_not_allowed"  # rejection reason: a unit outside the allowlist
DEFAULT_MAX_SENSORS = 1024
DEFAULT_EVICT_IDLE_S = 30.0


class TrackerSet:
    """One tracker per (unit, sensor); filters duplicates out of a `Parsed` drain.

    At most `max_sensors` sensors are tracked, so memory stays bounded whatever ids arrive
    (each holds `window` positions). A new sensor when the table is full takes the place of
    the least recently seen one idle for `evict_idle_s` or more (`evicted` counts them: its
    counters are forgotten); if none is that idle its records are rejected as `sensor_limit`.
    `allow_units` (None: any): records of other units are rejected as `unit_not_allowed`.

    A drain of `vector_from` records or more is accounted with numpy, a smaller one in plain
    Python (cheaper for a few records); both give the same result, `SeqTracker`'s.
    """

    def __init__(
        self,
        *,
        window: int = DEFAULT_WINDOW,
        max_sensors: int = DEFAULT_MAX_SENSORS,
        evict_idle_s: float = DEFAULT_EVICT_IDLE_S,
        allow_units: frozenset[str] | None = None,
        vector_from: int = 64,
    ) -> None:
        if window < 1 or max_sensors < 1:
            raise IngestError("window and max_sensors must be >= 1")
        self.window = window
        self.max_sensors = max_sensors
        self.evict_idle_s = evict_idle_s
        self.allow_units = allow_units
        self.vector_from = vector_from
        self.evicted = 0
        self._store = _Store(window=window, capacity=min(64, max_sensors))
        self._rows: dict[tuple[str, int], int] = {}  # (unit, sensor) -> row
        self._free: list[int] = list(range(self._store.capacity - 1, -1, -1))
        self._seen: list[float] = [0.0] * self._store.capacity  # row -> last time seen, s
        self._kind: list[int] = [0] * self._store.capacity  # row -> _KIND_CODE

    def __len__(self) -> int:
        return len(self._rows)

    def __contains__(self, key: tuple[str, int]) -> bool:
        return key in self._rows

    # --- the table ----------------------------------------------------------------------------
    def _row_for(self, key: tuple[str, int], now_s: float) -> int:
        """A row for a new sensor, or -1 if the table is full of sensors seen lately."""
        st = self._store
        if not self._free and st.capacity < self.max_sensors:
            old = st.capacity
            new = min(2 * old, self.max_sensors)
            st.grow(new)
            self._seen.extend([0.0] * (new - old))
            self._kind.extend([0] * (new - old))
            self._free = list(range(new - 1, old - 1, -1))
        if not self._free:
            self._evict(now_s)
        if not self._free:
            return -1
        row = self._free.pop()
        st.reset(row)
        self._kind[row] = 0
        self._seen[row] = now_s
        self._rows[key] = row
        return row

    def _evict(self, now_s: float) -> None:
        """Free the least recently seen rows idle for `evict_idle_s` (up to 16 at once, so
        that a burst of new sensors does not scan the table for each)."""
        seen, limit = self._seen, now_s - self.evict_idle_s
        idle = sorted((seen[r], r) for r in self._rows.values() if seen[r] <= limit)[:16]
        if not idle:
            return
        gone = {r for _, r in idle}
        for key in [k for k, r in self._rows.items() if r in gone]:
            del self._rows[key]
        self._free.extend(sorted(gone, reverse=True))
        self.evicted += len(gone)

    def _rows_of(self, parsed: Parsed, now_s: float) -> list[int]:
        """Row of each of `parsed.streams` (-1: refused, its records rejected)."""
        rows, seen, known = [], self._seen, self._rows
        allow = self.allow_units
        refused: dict[int, str] = {}
        for i, key in enumerate(parsed.streams):
            row = known.get(key)
            if row is not None:
                seen[row] = now_s  # before any eviction below: never one of this drain's
            elif allow is not None and key[0] not in allow:
                refused[i] = UNIT_REASON
                row = -1
            else:
                row = self._row_for(key, now_s)
                if row < 0:
                    refused[i] = LIMIT_REASON
            rows.append(row)
        if refused:
            parsed.refuse_streams(refused)
        return rows

    # --- a drain ------------------------------------------------------------------------------
    def apply(self, parsed: Parsed, *, now_s: float = 0.0) -> int:
        """Account every accepted record of `parsed` and remove the duplicates from it, in
        place (samples and status); `now_s` (monotonic s) dates the sensors seen, for
        eviction. Returns the number of duplicates removed."""
        if not parsed.streams:
            return 0
        rows_of = self._rows_of(parsed, now_s)
        kinds = self._kind
        # Every accepted record of the drain: stream, seq, t_us, arrival position.
        code: list[np.ndarray] = []
        seq: list[np.ndarray] = []
        t: list[np.ndarray] = []
        host: list[np.ndarray] = []
        pos: list[np.ndarray] = []
        tags: list[tuple[str, int]] = []
        for kind, col in parsed.columns.items():
            if len(col.stream):
                code.append(col.stream)
                seq.append(col.samples["seq"])
                t.append(col.samples["t_us"])
                host.append(col.samples["t_host_ns"])
                pos.append(col.pos)
                tags.append((kind, len(col.stream)))
                kc = _KIND_CODE[kind]
                for c in set(col.stream.tolist()):
                    kinds[rows_of[c]] = kc
        if parsed.status:
            st = parsed.status
            code.append(np.array([r.stream for r in st], dtype=np.int64))
            seq.append(np.array([r.seq for r in st], dtype=np.int64))
            t.append(np.array([r.t_us for r in st], dtype=np.int64))
            host.append(np.array([r.t_host_ns for r in st], dtype=np.int64))
            pos.append(np.array([r.index for r in st], dtype=np.int64))
            tags.append(("S", len(st)))
        if not tags:
            return 0
        one = len(tags) == 1
        c_all = code[0] if one else np.concatenate(code)
        s_all = seq[0] if one else np.concatenate(seq)
        t_all = t[0] if one else np.concatenate(t)
        h_all = (host[0] if one else np.concatenate(host)).astype(np.int64)
        p_all = pos[0] if one else np.concatenate(pos)
        if len(c_all) >= self.vector_from:
            row = np.asarray(rows_of, dtype=np.int64)[c_all]
            s64, t64 = s_all.astype(np.int64), t_all.astype(np.int64)
            keep = self._account_vector(row, s64, t64, h_all, p_all)
        else:
            keep = self._account_small(rows_of, c_all, s_all, t_all, h_all, p_all)
        if keep is None:
            return 0
        removed = int(len(keep) - keep.sum())
        start = 0
        for kind, n in tags:
            k = keep[start : start + n]
            start += n
            if k.all():
                continue
            if kind == "S":
                parsed.status = [r for r, kk in zip(parsed.status, k.tolist(), strict=True) if kk]
            else:
                parsed.columns[kind] = parsed.columns[kind].select(k)
        return removed

    def _account_small(self, rows_of, code, seq, t, host, pos) -> np.ndarray | None:
        """`_account_vector` in plain Python, for a few records; None if all are kept."""
        rows = [rows_of[c] for c in code.tolist()]
        ss, ts, hs, ps = seq.tolist(), t.tolist(), host.tolist(), pos.tolist()
        groups: dict[int, list[int]] = {}
        for i, r in enumerate(rows):
            g = groups.get(r)
            if g is None:
                groups[r] = [i]
            else:
                g.append(i)
        st, window = self._store, self.window
        newest, newest_t, started, counts = st.newest, st.newest_t, st.started, st.counts
        newest_h = st.newest_h
        w_row: list[int] = []
        w_pos: list[int] = []
        w_t: list[int] = []
        keep = None
        for r, idx in groups.items():
            if len(idx) > 1:
                idx.sort(key=ps.__getitem__)  # kinds were concatenated: back to arrival order
            plain = started[r] and len(idx) <= window
            if plain:
                p, t_prev, h_prev = newest[r], newest_t[r], newest_h[r]
                s_prev = p % SEQ_MOD
                ps_new = []
                for i in idx:
                    d = (ss[i] - s_prev) % SEQ_MOD
                    dt = ts[i] - t_prev
                    if not (
                        0 < d < HALF and dt >= 0 and d <= max_gap(claimable_us(dt, hs[i] - h_prev))
                    ):
                        plain = False
                        break
                    p += d
                    ps_new.append(p)
                    s_prev, t_prev, h_prev = ss[i], ts[i], hs[i]
            if plain:
                c = counts[r]
                c[0] += len(idx)
                c[1] += p - newest[r] - len(idx)
                newest[r], newest_t[r], newest_h[r] = p, t_prev, h_prev
                w_row += [r] * len(idx)
                w_pos += ps_new
                w_t += [ts[i] for i in idx]
                continue
            tr = SeqTracker(window=window, store=st, row=r)
            k = tr.update(
                np.array([ss[i] for i in idx]),
                np.array([ts[i] for i in idx]),
                np.array([hs[i] for i in idx]),
            )
            if not k.all():
                if keep is None:
                    keep = np.ones(len(rows), dtype=bool)
                keep[np.array(idx)[~k]] = False
        if w_row:
            wp = np.array(w_pos, dtype=np.int64)
            slots = wp % window
            st.ring_pos[w_row, slots] = wp
            st.ring_t[w_row, slots] = w_t
        return keep

    def _account_vector(
        self, row: np.ndarray, seq: np.ndarray, t: np.ndarray, host: np.ndarray, pos: np.ndarray
    ) -> np.ndarray | None:
        """Records (N,) with their tracker rows, in any order but with arrival positions `pos`
        -> keep (N,) bool (None: all kept). Sensors whose every record steps plainly forward
        are updated together; the others record by record (`SeqTracker`)."""
        n = len(row)
        st = self._store
        order = np.lexsort((pos, row))  # by sensor, then arrival
        r, s, tt, hh = row[order], seq[order], t[order], host[order]
        first = np.empty(n, dtype=bool)
        first[0] = True
        np.not_equal(r[1:], r[:-1], out=first[1:])
        starts = np.flatnonzero(first)
        gr_list = r[starts].tolist()  # the rows of the drain, one per group
        newest0 = np.array([st.newest[g] for g in gr_list], dtype=np.int64)
        prev_s = np.empty(n, dtype=np.int64)
        prev_s[1:] = s[:-1]
        prev_s[starts] = newest0 % SEQ_MOD
        prev_t = np.empty(n, dtype=np.int64)
        prev_t[1:] = tt[:-1]
        prev_t[starts] = [st.newest_t[g] for g in gr_list]
        prev_h = np.empty(n, dtype=np.int64)
        prev_h[1:] = hh[:-1]
        prev_h[starts] = [st.newest_h[g] for g in gr_list]
        step = (s - prev_s) % SEQ_MOD
        dt = tt - prev_t
        plain = (step >= 1) & (step < HALF) & (dt >= 0)
        claim = _claimable(np.maximum(dt, 0), hh - prev_h)
        plain &= step <= claim // GAP_US_PER_RECORD + GAP_SLACK
        ends = np.append(starts[1:], n)
        sizes = ends - starts
        # A group is plain if the sensor has started and every record is a plain step; more
        # than `window` records would write ring slots twice: those take the scalar path.
        bad = np.add.reduceat(~plain, starts) > 0
        bad |= ~np.array([st.started[g] for g in gr_list], dtype=bool)
        bad |= sizes > self.window
        keep = None
        if not bad.all():
            fast = ~np.repeat(bad, sizes)
            cum = np.cumsum(np.where(fast, step, 0))
            base = cum[starts] - step[starts]  # cumulated before each group
            p = np.repeat(newest0 - base, sizes) + cum
            ok = np.flatnonzero(~bad)
            last = ends[ok] - 1
            k_ok = sizes[ok]
            p_last = p[last]
            counts, newest, newest_t, newest_h = st.counts, st.newest, st.newest_t, st.newest_h
            # One pass over the plain sensors, every value computed above (a sensor is one
            # group: its row's newest is newest0).
            for rr, k, lost, lp, lt, lh in zip(
                r[starts[ok]].tolist(),
                k_ok.tolist(),
                (p_last - newest0[ok] - k_ok).tolist(),
                p_last.tolist(),
                tt[last].tolist(),
                hh[last].tolist(),
                strict=True,
            ):
                c = counts[rr]
                c[0] += k
                c[1] += lost
                newest[rr], newest_t[rr], newest_h[rr] = lp, lt, lh
            fr, fp = r[fast], p[fast]
            slots = fp % self.window
            st.ring_pos[fr, slots] = fp
            st.ring_t[fr, slots] = tt[fast]
        for g in np.flatnonzero(bad).tolist():
            a, b = int(starts[g]), int(ends[g])
            tr = SeqTracker(window=self.window, store=st, row=gr_list[g])
            k = tr.update(s[a:b], tt[a:b], hh[a:b])
            if not k.all():
                if keep is None:
                    keep = np.ones(n, dtype=bool)
                keep[order[a:b][~k]] = False
        return keep

    # --- reports --------------------------------------------------------------------------------
    def counts(self, unit: str, sensor: int) -> Counts:
        """The counters of a tracked sensor."""
        return self._store.snapshot(self._rows[(unit, sensor)])

    def resyncs(self) -> int:
        """Resyncs of the sensors tracked now, in total."""
        return sum(self._store.counts[r][5] for r in self._rows.values())

    def counters(self) -> list[SensorCounters]:
        """Current counters of every sensor, sorted by (unit, sensor)."""
        st = self._store
        out = []
        for (unit, sensor), row in sorted(self._rows.items()):
            received, lost, duplicate, late, reboots, resyncs = st.counts[row]
            out.append(
                SensorCounters(
                    unit=unit,
                    sensor=sensor,
                    kind=_KIND_NAME[self._kind[row]],  # type: ignore[arg-type]
                    received=received,
                    lost=lost,
                    duplicate=duplicate,
                    late=late,
                    reboots=reboots,
                    resyncs=resyncs,
                    last_t_us=st.newest_t[row],
                )
            )
        return out
