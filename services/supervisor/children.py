"""Child processes of the supervisor: start, watch, restart, stop — leaving none behind."""

from __future__ import annotations

import contextlib
import ctypes
import logging
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field

from services.supervisor.policy import RestartPolicy

log = logging.getLogger("kinestream.run")
_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    # Linux: the child gets SIGTERM if the supervisor itself is killed (even with kill -9).
    with contextlib.suppress(OSError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


@dataclass
class Child:
    name: str
    args: list[str]  # kinestream subcommand and its flags
    env: dict[str, str]
    policy: RestartPolicy = field(default_factory=RestartPolicy)
    proc: subprocess.Popen | None = None
    started_at: float = 0.0
    restart_at: float | None = None
    restarts: int = 0
    gave_up: bool = False

    def start(self) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "services.cli", *self.args],
            env=self.env,
            start_new_session=True,  # Ctrl-C reaches the supervisor, which stops children in order
            preexec_fn=_die_with_parent,
        )
        self.started_at = time.monotonic()
        self.restart_at = None
        log.info("started %s (pid %d)", self.name, self.proc.pid)

    def poll(self, now: float) -> None:
        """Restart a child that died, after its back-off delay."""
        if self.gave_up or self.proc is None:
            return
        if self.restart_at is not None:
            if now >= self.restart_at:
                self.restarts += 1
                self.start()
            return
        rc = self.proc.poll()
        if rc is None:
            return
        delay = self.policy.next_delay(now=now, ran_for_s=now - self.started_at)
        if delay is None:
            self.gave_up = True
            log.error("%s keeps dying (exit %s); not restarting it again", self.name, rc)
            return
        log.warning("%s exited with %s; restarting in %.1f s", self.name, rc, delay)
        self.restart_at = now + delay

    def signal(self, sig: int) -> None:
        if self.proc is not None and self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, sig)

    def wait(self, timeout: float) -> bool:
        if self.proc is None:
            return True
        try:
            self.proc.wait(timeout=max(timeout, 0.0))
            return True
        except subprocess.TimeoutExpired:
            return False


def stop_stage(children: list[Child], *, timeout_s: float) -> None:
    """SIGINT the children together; SIGKILL any still running after `timeout_s`."""
    for c in children:
        c.restart_at = None
        c.gave_up = True
        c.signal(signal.SIGINT)
    deadline = time.monotonic() + timeout_s
    late = [c for c in children if not c.wait(deadline - time.monotonic())]
    if not late:
        return
    for c in late:  # all at once: the stage's budget must not grow with the stragglers
        log.warning("%s did not stop in %.0f s; its threads, then kill", c.name, timeout_s)
        c.signal(signal.SIGUSR1)  # runtime.cli.stop_on_signals: tracebacks to stderr
    time.sleep(0.3)
    for c in late:
        c.signal(signal.SIGKILL)
    end = time.monotonic() + 2.0
    for c in late:
        c.wait(end - time.monotonic())
