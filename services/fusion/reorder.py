"""Per sensor, the first step: a reorder buffer that sorts late samples in and detects reboots.

Samples are held for `window_us` of unit time so that late ones (UDP reordering) are sorted
in; a sample older than the newest one released is dropped and counted; duplicates (same t_us)
are dropped. t_us going back by more than `reboot_back_us`, or seq disagreeing with t_us by
more than `seq_restart` records (loss moves both alike), is a reboot: the sensor restarts.
"""

from __future__ import annotations

import bisect
import itertools
from dataclasses import dataclass
from typing import Any

import numpy as np

from schemas.batches import IMU, BatchKind, concat

_EMPTY_IMU = IMU.empty(0)
SEQ_MASK = (1 << 32) - 1  # record counters wrap at 2^32


def consecutive_run(seq: np.ndarray, first: int) -> int:
    """How many leading samples have consecutive record counters (mod 2^32), the first equal to
    `first` (-1: any first). seq: (N,) uint32."""
    if not len(seq) or (first >= 0 and int(seq[0]) != first):
        return 0
    s = seq.astype(np.int64)
    bad = np.flatnonzero((s[1:] - s[:-1]) & SEQ_MASK != 1)
    return int(bad[0]) + 1 if len(bad) else len(s)


@dataclass
class Released:
    """Samples leaving a reorder buffer in t_us order; `reset` means a reboot came before."""

    samples: np.ndarray
    reset: bool = False


class ReorderBuffer:
    """Holds samples `window_us` of unit time so late ones sort in; detects unit reboots.

    kind: the batches' kind (their records); window_us: hold time, µs (0: release at once);
    reboot_back_us: t_us going back by more than this is a reboot; seq_restart: |seq step -
    t_us step| above this many records is a counter restart (a reboot too).

    `push` takes a batch; a pass block (`block.PassBlock`) decides the common case for many
    sensors at once and hands its decision to `take_block`, which checks that the samples
    continue the stream.

    Read-only outside (plain attributes: a pass reads them for every sensor): `pending`, how
    many samples are held; `held_records`, those samples as they are kept (an array, or from a
    pass block the buffer of their IMU records, made an array only when needed); `next_seq`,
    the record counter that continues the stream (-1: none released yet).
    """

    # Slots: a pass touches this state for every sensor; compact objects stay in cache.
    __slots__ = (
        "_held_last", "_last_seq", "_last_t", "duplicates", "held_records", "kind",
        "last_arrival_ns", "late_dropped", "next_seq", "pending", "period_us", "reboot_back_us",
        "reboots", "seq_restart", "window_us",
    )  # fmt: skip

    def __init__(
        self,
        *,
        window_us: int,
        reboot_back_us: int = 1_000_000,
        seq_restart: int = 8,
        kind: BatchKind = IMU,
    ) -> None:
        self.kind = kind
        self.window_us = int(window_us)
        self.reboot_back_us = int(reboot_back_us)
        self.seq_restart = int(seq_restart)
        self.period_us: float | None = None  # set by the filter once known (seq check)
        # Held samples, t_us ascending (see the class), their count and newest t_us.
        self.held_records: Any = None
        self.pending = 0
        self._held_last: int | None = None
        self._last_t: int | None = None  # newest released t_us
        self._last_seq: int | None = None
        self.next_seq = -1
        self.last_arrival_ns = 0
        self.late_dropped = 0
        self.duplicates = 0
        self.reboots = 0

    # --- state -----------------------------------------------------------------------------
    @property
    def newest(self) -> int | None:
        """Newest t_us seen in this epoch (held or released)."""
        return self._held_last if self.pending else self._last_t

    def _pending(self) -> np.ndarray | None:
        """The held samples as an array (None: nothing held)."""
        h = self.held_records
        if h is not None and not isinstance(h, np.ndarray):
            h = self.held_records = np.frombuffer(h, dtype=self.kind.dtype)
        return h

    def _released_to(self, last_t: int | None, last_seq: int | None) -> None:
        """The newest released sample is (last_t, last_seq); None: none (a new epoch)."""
        self._last_t, self._last_seq = last_t, last_seq
        self.next_seq = -1 if last_seq is None else (last_seq + 1) & SEQ_MASK

    def is_stale(self, now_ns: int, after_ns: int) -> bool:
        """Samples are held and the last batch arrived more than `after_ns` before `now_ns`."""
        return bool(self.pending) and now_ns - self.last_arrival_ns > after_ns

    # --- decisions -------------------------------------------------------------------------
    def is_reboot(self, t0: int, seq0: int, newest: int | None) -> bool:
        """Would a sample (t_us t0, seq0) start a new epoch: t_us far back from `newest`
        (`self.newest`), or a counter that disagrees with t_us?"""
        if newest is not None and t0 < newest - self.reboot_back_us:
            return True
        return self._seq_disagrees(t0, seq0)

    def _seq_disagrees(self, t0: int, seq0: int) -> bool:
        """The reboot check's second half: seq0 disagrees with t0 by more than loss explains."""
        last_t, last_seq = self._last_t, self._last_seq
        if last_t is None or last_seq is None or not self.period_us or t0 <= last_t:
            return False
        steps = (t0 - last_t) / self.period_us
        dseq = (seq0 - last_seq) % (1 << 32)
        if dseq >= 1 << 31:
            dseq -= 1 << 32  # behind
        d = abs(dseq - steps)
        return d > self.seq_restart and d > 0.1 * steps  # > max(...): no call, per sensor

    def _release_count(self, merged: np.ndarray, mt: list[int]) -> int:
        """How many of the sorted samples go on: those older than newest - window, and the run
        of consecutive record counters that continues the stream (nothing is missing before
        them, so waiting could sort nothing in). `block.PassBlock` computes the same for
        many sensors at once."""
        n_out = len(mt) if self.window_us == 0 else bisect.bisect_right(mt, mt[-1] - self.window_us)
        if n_out < len(mt):
            n_out = max(n_out, consecutive_run(merged["seq"], self.next_seq))
        return n_out

    def take_block(
        self,
        t0: int,
        seq0: int,
        tail: Any,
        n_tail: int,
        tail_last: int,
        last_t: int | None,
        last_seq: int,
        now_ns: int,
    ) -> bool:
        """A pass block's decision for new in-order samples from (t_us t0, seq0) on, if they
        simply continue the stream (after everything held or released, no reboot): hold `tail`
        (`n_tail` records, array or IMU records' buffer, newest t_us `tail_last`), the
        released ones end at (`last_t`, `last_seq`) (last_t None: none released). Else False,
        nothing changed: they go to `push`."""
        newest = self._held_last if self.pending else self._last_t
        if newest is not None and t0 <= newest:
            return False
        # t0 is after everything: of `is_reboot` only the counter check can apply.
        if self.period_us and self._last_seq is not None and self._seq_disagrees(t0, seq0):
            return False
        self._advance(tail, n_tail, tail_last, last_t, last_seq, now_ns)
        return True

    def _advance(
        self,
        tail: Any,
        n_tail: int,
        tail_last: int | None,
        last_t: int | None,
        last_seq: int | None,
        now_ns: int,
    ) -> None:
        """Hold `tail` (`n_tail` records, newest t_us `tail_last`); the released samples end at
        (`last_t`, `last_seq`), None: none."""
        self.last_arrival_ns = now_ns
        if n_tail:
            self.held_records, self.pending, self._held_last = tail, n_tail, tail_last
        else:
            self.held_records, self.pending, self._held_last = None, 0, None
        if last_t is not None:
            self._last_t, self._last_seq = last_t, last_seq
            self.next_seq = (last_seq + 1) & SEQ_MASK  # type: ignore[operator]

    # --- batches ---------------------------------------------------------------------------
    def push(self, x: np.ndarray, *, now_ns: int | None = None) -> list[Released]:
        """Add a batch (structured array with `t_us`, `seq`); returns what may go on now."""
        n = len(x)
        if n == 0:
            return []
        now = int(now_ns if now_ns is not None else x["t_host_ns"][-1])
        tv: list[int] = x["t_us"].tolist()
        in_order = all(a < b for a, b in itertools.pairwise(tv))
        newest = self.newest
        if in_order and (newest is None or tv[0] > newest):
            # The common case: the batch continues the stream, after everything held.
            out: list[Released] = []
            if self.is_reboot(tv[0], int(x["seq"][0]), newest):
                out += self._restart()
            if self.pending:
                p = self._pending()
                merged, mt = concat(self.kind, [p, x]), p["t_us"].tolist() + tv
            else:
                merged, mt = x, tv
            return out + self._release(merged, mt, now)
        return self._push_careful(x, tv, now_ns, now)

    def _push_careful(
        self, x: np.ndarray, tv: list[int], now_ns: int | None, now: int
    ) -> list[Released]:
        """Out of order, duplicates, late samples or a reboot."""
        out: list[Released] = []
        for i in range(1, len(tv)):
            if tv[i] < tv[i - 1] - self.reboot_back_us:
                # A reboot inside the batch: the samples before it belong to the old epoch.
                out += self.push(x[:i], now_ns=now_ns)
                return out + self.push(x[i:], now_ns=now_ns)
        self.last_arrival_ns = now
        i0 = int(np.argmin(x["t_us"]))
        if self.is_reboot(tv[i0], int(x["seq"][i0]), self.newest):
            out += self._restart()
        if self._last_t is not None:
            late = x["t_us"] <= self._last_t
            if late.any():
                self.late_dropped += int(late.sum())
                x = x[~late]
                if len(x) == 0:
                    return out
        merged = concat(self.kind, [self._pending(), x]) if self.pending else x
        merged = merged[np.argsort(merged["t_us"], kind="stable")]
        mt = merged["t_us"]
        dup = np.flatnonzero(mt[1:] == mt[:-1])
        if len(dup):
            self.duplicates += len(dup)
            merged = np.delete(merged, dup + 1)
        return out + self._release(merged, merged["t_us"].tolist(), now)

    def _release(self, merged: np.ndarray, mt: list[int], now_ns: int) -> list[Released]:
        """Release what `_release_count` says of the sorted samples; hold the rest."""
        n_out = self._release_count(merged, mt)
        held = len(mt) - n_out
        if n_out == 0:
            self._advance(merged, held, mt[-1], None, None, now_ns)
            return []
        r = merged[:n_out] if n_out < len(mt) else merged
        self._advance(merged[n_out:], held, mt[-1], mt[n_out - 1], int(r["seq"][-1]), now_ns)
        return [Released(r)]

    def _restart(self) -> list[Released]:
        out = self.flush()
        self.held_records, self.pending, self._held_last = None, 0, None
        self._released_to(None, None)
        self.reboots += 1
        return [*out, Released(_EMPTY_IMU, reset=True)]

    def flush(self) -> list[Released]:
        """Release everything held (end of stream, or a stale buffer)."""
        if not self.pending:
            return []
        r = self._pending()
        assert r is not None
        self._released_to(self._held_last, int(r["seq"][-1]))
        self.held_records, self.pending, self._held_last = None, 0, None
        return [Released(r)]
