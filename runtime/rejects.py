"""Refusals counted by reason, and logged at most once per reason per period (every service
that takes input from the network: a flood of junk must not fill the log)."""

from __future__ import annotations

import logging
from collections import Counter


class RejectLog:
    """At most one log line per rejection reason per `period_s`.

    The first rejection of a reason is reported at once; later ones are summed and reported
    (with one example) once the period since that reason's last line is over. `noun` names
    what is counted in the lines ("record(s)", "message(s)").
    """

    def __init__(self, *, period_s: float = 10.0, noun: str = "message(s)") -> None:
        self.period_s = period_s
        self.noun = noun
        self._pending: Counter[str] = Counter()
        self._example: dict[str, str] = {}  # reason -> one example (the first since its line)
        self._last: dict[str, float] = {}  # reason -> time of its last line, s

    def note(self, reason: str, n: int = 1, *, example: str = "") -> None:
        """`n` refusals for `reason`; `example` says what one of them was (kept short)."""
        self._pending[reason] += n
        self._example.setdefault(reason, example[:300])

    def lines(self, now_s: float) -> list[str]:
        """The log lines due at `now_s` (monotonic seconds)."""
        out = []
        for reason in sorted(self._pending):
            last = self._last.get(reason)
            if last is not None and now_s - last < self.period_s:
                continue
            n = self._pending.pop(reason)
            example = self._example.pop(reason, "")
            since = "" if last is None else f" in the last {now_s - last:.0f} s"
            tail = f", e.g. {example}" if example else ""
            out.append(f"rejected {n} {self.noun} [{reason}]{since}{tail}")
            self._last[reason] = now_s
        return out

    def log(self, logger: logging.Logger, now_s: float, *, level: int = logging.WARNING) -> None:
        """Write the lines due at `now_s` to `logger`."""
        if self._pending:
            for line in self.lines(now_s):
                logger.log(level, "%s", line)


class Refusals:
    """A service's refusals: `counts` (reason -> n, for its health report) and their
    rate-limited log (`RejectLog`) in one call, `refuse`."""

    def __init__(
        self,
        logger: logging.Logger,
        *,
        clock,
        period_s: float = 10.0,
        noun: str = "message(s)",
    ) -> None:
        self.counts: Counter[str] = Counter()
        self._log = RejectLog(period_s=period_s, noun=noun)
        self._logger = logger
        self._clock = clock  # monotonic seconds

    def refuse(self, reason: str, n: int = 1, *, example: str = "") -> None:
        self.counts[reason] += n
        self._log.note(reason, n, example=example)
        self._log.log(self._logger, self._clock())

    def flush(self) -> None:
        """Log what is due (call now and then: refusals summed since a reason's last line)."""
        self._log.log(self._logger, self._clock())
