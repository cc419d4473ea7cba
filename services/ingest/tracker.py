"""Per-sensor `seq` accounting, pure: received, lost, duplicate, late and reboots.

The datasheet's `seq` counts every record of a (unit, sensor) (status records included) and
wraps at 2^32. A tracker keeps, per epoch (power cycle), the first and newest position on an
unwrapped axis and a ring of the last `window` positions seen with their `t_us`, so that

    lost = (newest - origin + 1) - distinct records received          (exact at any time)

- forward by 1..2^31-1 with `t_us` not going back: normal; a gap of k counts k-1 lost;
- a position seen in the window with the same `t_us`: duplicate (dropped, not published);
- behind the newest, not seen, within the window, and its `t_us` fits between its seen
  neighbours: late (published; un-counted from lost, or extends the epoch backwards);
- anything else (forward with `t_us` going back, a seen position with another `t_us`, behind
  by `window` or more, a `t_us` that does not fit): the unit restarted: a reboot, new epoch.

Records are processed in arrival order; runs of in-order records take a vectorised path.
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


@dataclass
class Counts:
    received: int = 0  # distinct records accepted (late ones included)
    lost: int = 0
    duplicate: int = 0
    late: int = 0
    reboots: int = 0
    last_t_us: int = 0


class SeqTracker:
    """Sequence accounting of one (unit, sensor) stream; `window` records of memory."""

    def __init__(self, *, window: int = DEFAULT_WINDOW) -> None:
        if window < 1:
            raise IngestError("window must be >= 1")
        self.window = window
        self.counts = Counts()
        self._started = False
        # Unwrapped position held by each slot (positions may be negative: EMPTY is not one).
        self._ring_pos = np.full(window, EMPTY, dtype=np.int64)
        self._ring_t = np.zeros(window, dtype=np.int64)
        self._new_epoch(0, 0)

    # --- state ------------------------------------------------------------------------------
    def _new_epoch(self, seq: int, t_us: int) -> None:
        self._origin = self._newest = seq  # unwrapped positions; epoch starts at the wire seq
        self._origin_t = self._newest_t = t_us
        self._ring_pos.fill(EMPTY)

    def _mark(self, pos: int, t_us: int) -> None:
        slot = pos % self.window
        self._ring_pos[slot] = pos
        self._ring_t[slot] = t_us

    # --- public -----------------------------------------------------------------------------
    def update(self, seq: np.ndarray, t_us: np.ndarray) -> np.ndarray:
        """Account records in arrival order; `seq` (N,) 0..2^32-1, `t_us` (N,) µs.

        Returns keep (N,) bool: False for duplicates (not to be published).
        """
        s = np.asarray(seq, dtype=np.int64)
        t = np.asarray(t_us, dtype=np.int64)
        n = len(s)
        keep = np.ones(n, dtype=bool)
        if n == 0:
            return keep
        # Pairs (j-1, j) that are a plain step forward: seq +1..2^31-1, t_us not going back.
        step = (s[1:] - s[:-1]) % SEQ_MOD
        plain = (step >= 1) & (step < HALF) & (t[1:] >= t[:-1])
        breaks = np.flatnonzero(~plain) + 1  # records that start a new run
        i = 0
        while i < n:
            keep[i] = self._one(int(s[i]), int(t[i]))
            i += 1
            # If record i-1 became the newest, the plain run after it needs no scalar checks.
            if i < n and self._newest % SEQ_MOD == s[i - 1] and self._newest_t == t[i - 1]:
                b = int(np.searchsorted(breaks, i))  # the first break at or after i ends it
                k = int(breaks[b]) if b < len(breaks) else n
                if k > i:
                    self._run(step[i - 1 : k - 1], t[i:k])
                    i = k
        self.counts.last_t_us = self._newest_t
        return keep

    def _run(self, steps: np.ndarray, t: np.ndarray) -> None:
        """Records that each step forward of the previous one (vectorised)."""
        pos = self._newest + np.cumsum(steps)
        n = len(pos)
        self.counts.received += n
        self.counts.lost += int(pos[-1] - self._newest) - n
        self._newest = int(pos[-1])
        self._newest_t = int(t[-1])
        tail = slice(max(0, n - self.window), n)  # distinct slots: the last `window` only
        slots = pos[tail] % self.window
        self._ring_pos[slots] = pos[tail]
        self._ring_t[slots] = t[tail]

    def _one(self, seq: int, t: int) -> bool:
        c = self.counts
        if not self._started:
            self._started = True
            self._new_epoch(seq, t)
            self._mark(seq, t)
            c.received += 1
            return True
        d = (seq - self._newest) % SEQ_MOD
        if 0 < d < HALF:
            if t < self._newest_t:
                return self._reboot(seq, t)
            c.received += 1
            c.lost += d - 1
            self._newest += d
            self._newest_t = t
            self._mark(self._newest, t)
            return True
        back = (SEQ_MOD - d) % SEQ_MOD
        if back >= self.window:
            return self._reboot(seq, t)
        pos = self._newest - back
        slot = pos % self.window
        if self._ring_pos[slot] == pos:
            if self._ring_t[slot] == t:
                c.duplicate += 1
                return False
            return self._reboot(seq, t)
        if not self._fits(pos, t):
            return self._reboot(seq, t)
        c.received += 1
        c.late += 1
        if pos > self._origin:
            c.lost -= 1
        else:
            c.lost += self._origin - pos - 1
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

    def _reboot(self, seq: int, t: int) -> bool:
        self.counts.reboots += 1
        self.counts.received += 1
        self._new_epoch(seq, t)
        self._mark(seq, t)
        return True


LIMIT_REASON = "sensor_limit"  # rejection reason: a new sensor beyond `max_sensors`
DEFAULT_MAX_SENSORS = 1024


class TrackerSet:
    """One `SeqTracker` per (unit, sensor); filters duplicates out of a `Parsed` drain.

    At most `max_sensors` sensors are tracked, so memory stays bounded whatever ids arrive
    (each tracker holds `window` positions); records of further sensors are rejected as
    `sensor_limit`.
    """

    def __init__(
        self, *, window: int = DEFAULT_WINDOW, max_sensors: int = DEFAULT_MAX_SENSORS
    ) -> None:
        self.window = window
        self.max_sensors = max_sensors
        self.trackers: dict[tuple[str, int], SeqTracker] = {}
        self.kinds: dict[tuple[str, int], str] = {}

    def _refuse_beyond_limit(self, parsed: Parsed) -> None:
        known = self.trackers
        new = dict.fromkeys(
            k
            for k in [
                *(b[:2] for b in parsed.batches),
                *((r.unit, r.sensor) for r in parsed.status),
            ]
            if k not in known
        )
        room = self.max_sensors - len(known)
        if len(new) <= room:
            return
        refused = set(list(new)[max(room, 0) :])
        for key in [k for k in parsed.batches if k[:2] in refused]:
            n = len(parsed.batches.pop(key))
            del parsed.order[key]
            parsed.reject(LIMIT_REASON, f"unit {key[0]} sensor {key[1]}", datagram=-1, n=n)
        kept = [r for r in parsed.status if (r.unit, r.sensor) not in refused]
        for r in parsed.status:
            if (r.unit, r.sensor) in refused:
                parsed.reject(LIMIT_REASON, f"unit {r.unit} sensor {r.sensor}", datagram=-1)
        parsed.status = kept

    def tracker(self, unit: str, sensor: int) -> SeqTracker:
        key = (unit, sensor)
        tr = self.trackers.get(key)
        if tr is None:
            tr = self.trackers[key] = SeqTracker(window=self.window)
        return tr

    def apply(self, parsed: Parsed) -> int:
        """Account every accepted record of `parsed` and remove the duplicates from it, in
        place (batches and status). Returns the number of duplicates removed."""
        self._refuse_beyond_limit(parsed)
        streams: dict[tuple[str, int], list[tuple[str, np.ndarray, np.ndarray, np.ndarray]]] = {}
        for (unit, sensor, kind), arr in parsed.batches.items():
            order = parsed.order[(unit, sensor, kind)]
            streams.setdefault((unit, sensor), []).append((kind, arr["seq"], arr["t_us"], order))
            self.kinds[(unit, sensor)] = kind
        by: dict[tuple[str, int], list[int]] = {}
        if parsed.status:
            st = parsed.status
            for j, rec in enumerate(st):
                by.setdefault((rec.unit, rec.sensor), []).append(j)
            for key, js in by.items():
                streams.setdefault(key, []).append(
                    (
                        "S",
                        np.array([st[j].seq for j in js], dtype=np.int64),
                        np.array([st[j].t_us for j in js], dtype=np.int64),
                        np.array([st[j].index for j in js], dtype=np.int64),
                    )
                )
                self.kinds.setdefault(key, "R")
        removed = 0
        drop_status: set[int] = set()
        for (unit, sensor), parts in streams.items():
            tr = self.tracker(unit, sensor)
            if len(parts) == 1:
                kind, seq, t_us, _ = parts[0]
                keeps = [tr.update(seq, t_us)]
            else:
                order = np.concatenate([p[3] for p in parts])
                arrival = np.argsort(order, kind="stable")
                keep_sorted = tr.update(
                    np.concatenate([p[1] for p in parts])[arrival],
                    np.concatenate([p[2] for p in parts])[arrival],
                )
                keep = np.empty_like(keep_sorted)
                keep[arrival] = keep_sorted
                bounds = np.cumsum([0] + [len(p[1]) for p in parts])
                keeps = [keep[bounds[i] : bounds[i + 1]] for i in range(len(parts))]
            for (kind, *_), k in zip(parts, keeps, strict=True):
                if k.all():
                    continue
                removed += int((~k).sum())
                if kind == "S":
                    idx = by[(unit, sensor)]
                    drop_status.update(j for j, kk in zip(idx, k.tolist(), strict=True) if not kk)
                else:
                    key = (unit, sensor, kind)
                    parsed.batches[key] = parsed.batches[key][k]
                    parsed.order[key] = parsed.order[key][k]
                    if not len(parsed.batches[key]):
                        del parsed.batches[key], parsed.order[key]
        if drop_status:
            parsed.status = [r for j, r in enumerate(parsed.status) if j not in drop_status]
        return removed

    def counters(self) -> list[SensorCounters]:
        """Current counters of every sensor, sorted by (unit, sensor)."""
        out = []
        for (unit, sensor), tr in sorted(self.trackers.items()):
            c = tr.counts
            out.append(
                SensorCounters(
                    unit=unit,
                    sensor=sensor,
                    kind=self.kinds.get((unit, sensor), "R"),  # type: ignore[arg-type]
                    received=c.received,
                    lost=c.lost,
                    duplicate=c.duplicate,
                    late=c.late,
                    reboots=c.reboots,
                    last_t_us=c.last_t_us,
                )
            )
        return out
