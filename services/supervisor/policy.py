"""Pure restart policy: when a child that died may be started again."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field


@dataclass
class RestartPolicy:
    """Exponential back-off, reset after a healthy run; gives up after a crash loop.

    base_s: first delay (s); max_s: longest delay (s); healthy_s: a run this long resets the
    back-off; burst / window_s: at most `burst` restarts inside `window_s` seconds.
    """

    base_s: float = 0.2
    max_s: float = 5.0
    healthy_s: float = 10.0
    burst: int = 10
    window_s: float = 60.0
    _delay: float = field(default=0.0, init=False)
    _restarts: deque[float] = field(default_factory=deque, init=False)

    def next_delay(self, *, now: float, ran_for_s: float) -> float | None:
        """Seconds to wait before restarting a child that ran `ran_for_s`; None = give up."""
        while self._restarts and now - self._restarts[0] > self.window_s:
            self._restarts.popleft()
        if len(self._restarts) >= self.burst:
            return None
        if ran_for_s >= self.healthy_s:
            self._delay = 0.0
        self._delay = self.base_s if self._delay == 0.0 else min(self._delay * 2, self.max_s)
        self._restarts.append(now)
        return self._delay
