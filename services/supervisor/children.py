"""Child processes of the supervisor: start, watch, restart, stop — leaving none behind.

With `standby`, each child keeps a warm spare (services/supervisor/standby.py: the service
imported, waiting): a child that died is replaced by its spare, which only has to open its
Zenoh session; a new spare is made once the replacement has run for `SPARE_AFTER_S` (its
imports would compete with the replacement's start for the CPU).
"""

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
SPARE_AFTER_S = 3.0  # a new spare this long after a (re)start
_SPARE_FAILURES = 3  # spares that died on their own before being used: no more spares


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
    standby: bool = False  # keep a warm spare (services/supervisor/standby.py)
    spare: subprocess.Popen | None = None
    spare_failures: int = 0

    def start(self) -> None:
        spare, self.spare = self.spare, None
        if spare is not None and spare.poll() is None and self._go(spare):
            self.proc = spare
            log.info("started %s from its standby (pid %d)", self.name, spare.pid)
        else:
            if spare is not None:
                self._end(spare)
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "services.cli", *self.args],
                env=self.env,
                start_new_session=True,  # Ctrl-C reaches the supervisor, which stops children
                preexec_fn=_die_with_parent,
            )
            log.info("started %s (pid %d)", self.name, self.proc.pid)
        self.started_at = time.monotonic()
        self.restart_at = None

    @staticmethod
    def _go(spare: subprocess.Popen) -> bool:
        try:
            assert spare.stdin is not None
            spare.stdin.write(b"go\n")
            spare.stdin.close()
            return True
        except (OSError, ValueError):  # it died meanwhile
            return False

    @staticmethod
    def _end(spare: subprocess.Popen) -> None:
        """A spare that is not needed: it holds nothing yet (no file, no socket), so kill."""
        with contextlib.suppress(ProcessLookupError):
            os.killpg(spare.pid, signal.SIGKILL)
        with contextlib.suppress(OSError, ValueError):
            if spare.stdin is not None:
                spare.stdin.close()
        with contextlib.suppress(subprocess.TimeoutExpired):
            spare.wait(timeout=2.0)

    def _make_spare(self) -> None:
        self.spare = subprocess.Popen(
            [sys.executable, "-m", "services.supervisor.standby", *self.args],
            env=self.env,
            stdin=subprocess.PIPE,
            start_new_session=True,
            preexec_fn=_die_with_parent,
        )

    def drop_spare(self) -> None:
        self.standby = False
        spare, self.spare = self.spare, None
        if spare is not None:
            self._end(spare)

    def _keep_spare(self, now: float) -> None:
        if self.spare is not None and self.spare.poll() is not None:  # died unused
            self.spare_failures += 1
            log.warning("%s: its standby exited with %s", self.name, self.spare.returncode)
            self.spare = None
            if self.spare_failures >= _SPARE_FAILURES:
                log.error("%s: standbys keep dying; restarting it cold", self.name)
                self.standby = False
        if self.spare is None and self.standby and now - self.started_at >= SPARE_AFTER_S:
            self._make_spare()

    def poll(self, now: float) -> None:
        """Restart a child that died, after its back-off delay."""
        if self.gave_up or self.proc is None:
            return
        if self.standby or self.spare is not None:
            self._keep_spare(now)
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
        ready = self.spare is not None and self.spare.poll() is None
        if ready and delay <= self.policy.base_s:  # the first death after a good run: the
            delay = 0.0  # spare costs no Python start, so no back-off (a loop still gets one)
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
        c.drop_spare()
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
