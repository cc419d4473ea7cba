"""Align two segment streams of one joint on the session timeline (pure; numpy in, numpy out).

The two segments of a joint come from different sensors, sometimes different units, so their
samples do not share timestamps. A `JointAligner` emits on the distal segment's timestamps (the
stream rate) and SLERPs the proximal segment to those times:

- a distal sample is decided once the proximal stream has reached its time (bracketed), or once
  it has waited `max_wait_ns` of wall-clock time (or on `flush`) without that happening;
- the proximal orientation is interpolated between the two bracketing samples when they are at
  most `stale_ns` apart; within `tolerance_ns` of a proximal sample its value is held (never
  extrapolated further); otherwise the proximal segment is stale: the sample is not emitted and
  is counted in `stale`;
- a distal gap longer than `stale_ns` (the distal segment stale) counts the proximal samples
  that fall into it, as does a distal stream that stops while the proximal one goes on.

Times are int64 ns (session clock); quaternions (N, 4) w, x, y, z, segment -> ENU.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import pairwise

import numpy as np

from schemas.quat import qslerp

MS = 1_000_000  # ns
KEEP_NS = 5_000 * MS  # proximal history kept at most (ns)
_NEVER = np.iinfo(np.int64).max  # "no sample on this side"


@dataclass
class Aligned:
    """Aligned samples: `t_ns` (M,) int64, `q_prox`, `q_dist` (M, 4); `stale` skipped now."""

    t_ns: np.ndarray
    q_prox: np.ndarray
    q_dist: np.ndarray
    stale: int = 0

    def __len__(self) -> int:
        return len(self.t_ns)


def _empty_aligned(stale: int = 0) -> Aligned:
    return Aligned(np.zeros(0, np.int64), np.zeros((0, 4)), np.zeros((0, 4)), stale)


def _joined(parts: list[tuple[np.ndarray, np.ndarray, int]]) -> tuple[np.ndarray, np.ndarray]:
    """Times (N,) and quaternions (N, 4) of queued parts, in queue order."""
    t = np.concatenate([x[0] for x in parts])
    q = np.concatenate([x[1] for x in parts])
    if t.dtype != np.int64 or q.dtype != np.float64 or q.ndim != 2:  # not the engine's columns
        t = np.concatenate([np.asarray(x[0], dtype=np.int64) for x in parts])
        q = np.concatenate([np.asarray(x[1], dtype=np.float64).reshape(-1, 4) for x in parts])
    return t, q


class _Stream:
    """Time-sorted buffer of one segment: t (K,) ns, q (K, 4), arrival (K,) wall-clock ns.

    `append` only queues (cheap per message); `merge` sorts the queue in once per pull.
    """

    def __init__(self) -> None:
        self.t = np.zeros(0, np.int64)
        self.q = np.zeros((0, 4))
        self.arrival = np.zeros(0, np.int64)
        self.last_t: int | None = None  # newest time ever accepted (survives trimming)
        self._queue: list[tuple[np.ndarray, np.ndarray, int]] = []

    def append(self, t_ns: np.ndarray, quat: np.ndarray, arrival_ns: int) -> None:
        if len(t_ns):
            self._queue.append((t_ns, quat, arrival_ns))

    @property
    def queued(self) -> int:
        return sum(len(x[0]) for x in self._queue) if self._queue else 0

    def merge(self) -> int:
        """Sort the queued samples in; returns how many were dropped (not newer than the
        newest accepted, or duplicates)."""
        if not self._queue:
            return 0
        parts, self._queue = self._queue, []
        if len(parts) == 1:
            t0, q0, a0 = parts[0]
            t = np.asarray(t0, dtype=np.int64)
            q = np.asarray(q0, dtype=np.float64).reshape(-1, 4)
            arr = np.full(len(t), a0, np.int64)
        else:
            t = np.concatenate([np.asarray(x[0], dtype=np.int64) for x in parts])
            q = np.concatenate([np.asarray(x[1], dtype=np.float64).reshape(-1, 4) for x in parts])
            lengths = [len(x[0]) for x in parts]
            arr = np.repeat(np.array([x[2] for x in parts], np.int64), lengths)
        n_in = len(t)
        if n_in > 1 and np.any(t[1:] <= t[:-1]):
            order = np.argsort(t, kind="stable")
            t, q, arr = t[order], q[order], arr[order]
            keep = np.concatenate([[True], t[1:] > t[:-1]])
            t, q, arr = t[keep], q[keep], arr[keep]
        if self.last_t is not None and t[0] <= self.last_t:
            newer = t > self.last_t
            t, q, arr = t[newer], q[newer], arr[newer]
        if len(t):
            if len(self.t):
                self.t = np.concatenate([self.t, t])
                self.q = np.concatenate([self.q, q])
                self.arrival = np.concatenate([self.arrival, arr])
            else:
                self.t, self.q, self.arrival = t, q, arr
            self.last_t = int(t[-1])
        return n_in - len(t)

    def drop_first(self, n: int) -> None:
        if n > 0:
            self.t, self.q, self.arrival = self.t[n:], self.q[n:], self.arrival[n:]

    def __len__(self) -> int:
        return len(self.t)


class JointAligner:
    """Pairs the proximal and distal segment streams of one joint (see the module docstring).

    `stale_ns` a segment older than this is stale (default 100 ms); `tolerance_ns` how far a
    proximal sample may be held past its time (default 10 ms); `max_wait_ns` how long (wall
    clock) a distal sample waits for the proximal stream (default 250 ms).
    """

    def __init__(
        self,
        *,
        stale_ns: int = 100 * MS,
        tolerance_ns: int = 10 * MS,
        max_wait_ns: int = 250 * MS,
    ) -> None:
        self.stale_ns = int(stale_ns)
        self.tolerance_ns = int(tolerance_ns)
        self.max_wait_ns = int(max_wait_ns)
        self._prox = _Stream()
        self._dist = _Stream()
        self._last_decided: int | None = None  # newest decided distal time
        self._counted_until: int | None = None  # proximal samples up to here already counted
        self.stale = 0  # samples skipped because a segment was stale (total)
        self.dropped = 0  # out-of-order or duplicate input samples (total)

    # --- input -----------------------------------------------------------------------------
    def push_proximal(self, t_ns: np.ndarray, quat: np.ndarray, *, now_ns: int = 0) -> None:
        """Add proximal samples: times (N,) ns, quaternions (N, 4); `now_ns` wall-clock arrival."""
        self._prox.append(t_ns, quat, now_ns)

    def push_distal(self, t_ns: np.ndarray, quat: np.ndarray, *, now_ns: int = 0) -> None:
        """Add distal samples: times (N,) ns, quaternions (N, 4); `now_ns` wall-clock arrival."""
        self._dist.append(t_ns, quat, now_ns)

    @property
    def pending(self) -> int:
        """Distal samples waiting for the proximal stream (or a pull)."""
        return len(self._dist) + self._dist.queued

    @property
    def has_input(self) -> bool:
        """Samples were pushed since the last pull."""
        return bool(self._prox._queue or self._dist._queue)

    # --- output ----------------------------------------------------------------------------
    def pull(self, *, now_ns: int = 0, flush: bool = False) -> Aligned:
        """Decide what can be decided; returns the aligned samples and the newly stale count.

        `now_ns` the clock of the pushes' `now_ns`; `flush` decides everything.
        """
        fast = self._pull_shared_times()
        if fast is not None:
            return fast
        self.dropped += self._prox.merge() + self._dist.merge()
        stale = self._count_dead_distal(now_ns, flush)
        d, p = self._dist, self._prox
        if len(d) == 0:
            self._trim_proximal()
            self.stale += stale
            return _empty_aligned(stale)
        n_ready = int(np.searchsorted(d.t, p.t[-1], side="right")) if len(p) else 0
        if flush:
            n_timeout = len(d)
        else:
            n_timeout = int(np.searchsorted(d.arrival, now_ns - self.max_wait_ns, side="right"))
        n = max(n_ready, n_timeout)
        if n == 0:
            self.stale += stale
            return _empty_aligned(stale)
        td, qd = d.t[:n], d.q[:n]
        stale += self._count_distal_gaps(td)
        valid, qp = self._interpolate(td)
        stale += int(n - np.count_nonzero(valid))
        self._last_decided = int(td[-1])
        out = Aligned(td[valid].copy(), qp[valid], qd[valid].copy(), stale)
        d.drop_first(n)
        self._trim_proximal()
        self.stale += stale
        return out

    # --- internals -------------------------------------------------------------------------
    def _pull_shared_times(self) -> Aligned | None:
        """The common case in a few Python steps: both segments on one unit, so the batches
        since the last pull have the same times on both sides, newer than anything seen, no
        distal sample waiting and no gap beyond `stale_ns`. Then every distal sample pairs with the
        proximal sample of its own time, which is what the general path computes too (its
        `exact` case, bit for bit); anything else (None) takes the general path."""
        p, d = self._prox, self._dist
        if len(d) or not p._queue or not d._queue:
            return None
        if len(p._queue) == 1 and len(d._queue) == 1:
            (tp, qp, ap), (td, qd, _) = p._queue[0], d._queue[0]
        else:  # several rounds queued (a backlog): the same, over their concatenation
            tp, qp = _joined(p._queue)
            td, qd = _joined(d._queue)
            ap = p._queue[-1][2]  # the newest proximal sample's arrival (times increase)
        n = len(td)
        if len(tp) != n:
            return None
        if n == 1:
            first = last = int(td[0])
            if int(tp[0]) != first:
                return None
        elif n <= 32 and tp.dtype == td.dtype == np.int64:
            # A few samples (a pass of a live stream): plain Python costs less than numpy's
            # calls; equal int64 arrays are equal bytes.
            if tp.tobytes() != td.tobytes():
                return None
            ts = td.tolist()
            stale = self.stale_ns
            if not all(0 < b - a <= stale for a, b in pairwise(ts)):
                return None
            first, last = ts[0], ts[-1]
        else:
            if not (tp == td).all():
                return None
            step = td[1:] - td[:-1]
            if step.min() <= 0 or step.max() > self.stale_ns:
                return None
            first, last = int(td[0]), int(td[-1])
        if (p.last_t is not None and first <= p.last_t) or (
            d.last_t is not None and first <= d.last_t
        ):
            return None
        if self._last_decided is not None and first - self._last_decided > self.stale_ns:
            return None
        t = np.asarray(td, dtype=np.int64)
        q_prox = np.asarray(qp, dtype=np.float64).reshape(-1, 4)
        q_dist = np.asarray(qd, dtype=np.float64).reshape(-1, 4)
        p._queue, d._queue = [], []
        # What the general path leaves: the newest proximal sample (the one at the decided
        # time) for the next interpolation, no distal sample.
        p.t, p.q, p.arrival = t[-1:], q_prox[-1:], np.array((ap,), np.int64)
        p.last_t = d.last_t = self._last_decided = last
        # The inputs are not copied: nothing downstream writes into them (the engine's are
        # read-only views of the received bundle).
        return Aligned(t, q_prox, q_dist, 0)

    def _interpolate(self, td: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Proximal orientation at distal times `td` (M,): (valid (M,) bool, quats (M, 4))."""
        p = self._prox
        m = len(td)
        if len(p) == 0:
            return np.zeros(m, bool), np.zeros((m, 4))
        tp, k = p.t, len(p.t)
        i = np.searchsorted(tp, td, side="left")  # tp[i-1] < td <= tp[i]
        hi = np.minimum(i, k - 1)
        t_hi = tp[hi]
        exact = (i < k) & (t_hi == td)
        if exact.all():
            # Both sensors on one unit share their timestamps: nothing to interpolate.
            return exact, p.q[hi]
        has_lo, has_hi = i > 0, i < k
        lo = np.maximum(i - 1, 0)
        t_lo = tp[lo]
        gap = t_hi - t_lo
        bracket = has_lo & has_hi & (gap <= self.stale_ns)
        d_lo = np.where(has_lo, td - t_lo, _NEVER)
        d_hi = np.where(has_hi, t_hi - td, _NEVER)
        hold = np.minimum(d_lo, d_hi) <= self.tolerance_ns
        valid = exact | bracket | hold
        # Bracketed: interpolate; otherwise hold the nearer sample (f = 0 -> lo, 1 -> hi).
        f_bracket = (td - t_lo) / np.maximum(gap, 1)
        f = np.where(bracket, f_bracket, np.where(d_hi <= d_lo, 1.0, 0.0))
        f = np.where(exact, 1.0, f)
        return valid, qslerp(p.q[lo], p.q[hi], f)

    def _count_distal_gaps(self, td: np.ndarray) -> int:
        """Proximal samples inside distal gaps longer than `stale_ns` (distal stale there)."""
        if len(self._prox) == 0:
            return 0
        edges = td if self._last_decided is None else np.concatenate([[self._last_decided], td])
        big = np.flatnonzero(np.diff(edges) > self.stale_ns)
        count = 0
        for g in big:
            a, b = int(edges[g]), int(edges[g + 1])
            if self._counted_until is not None:
                a = max(a, self._counted_until)
            if b > a:
                tp = self._prox.t
                count += int(
                    np.searchsorted(tp, b, side="left") - np.searchsorted(tp, a, side="right")
                )
                self._counted_until = b
        return count

    def _count_dead_distal(self, now_ns: int, flush: bool) -> int:
        """Count proximal samples past the distal stream's end once they waited `max_wait_ns`."""
        p = self._prox
        if self._last_decided is None or len(self._dist) or len(p) == 0:
            return 0
        start = self._last_decided if self._counted_until is None else self._counted_until
        start = max(start, self._last_decided)
        if flush:
            n_old = len(p)
        else:
            n_old = int(np.searchsorted(p.arrival, now_ns - self.max_wait_ns, side="right"))
        if n_old == 0 or p.t[n_old - 1] - self._last_decided <= self.stale_ns:
            return 0
        end = int(p.t[n_old - 1])
        lo = int(np.searchsorted(p.t, start, side="right"))
        count = max(0, n_old - lo)
        self._counted_until = max(end, start)
        return count

    def _trim_proximal(self) -> None:
        """Keep the proximal samples still needed: from the last one at/before the decided time."""
        p = self._prox
        if len(p) == 0:
            return
        # Bounded memory whatever the distal stream does: a few seconds at most.
        keep_t = int(p.t[-1]) - KEEP_NS
        if self._last_decided is not None:
            keep_t = max(keep_t, self._last_decided)
        if self._counted_until is not None:
            keep_t = max(keep_t, self._counted_until)
        i = int(np.searchsorted(p.t, keep_t, side="right")) - 1
        p.drop_first(max(i, 0))
