"""`python -m services.supervisor.standby <command> [args]`: a warm standby of one service.

Starting a service is mostly importing it (numpy, scipy, zenoh, pydantic: 1.4-3.6 s each on a
busy two-core host, measured in docs/benchmarks.md). A standby does that ahead of time, names
itself `ks-standby` (/proc/<pid>/comm), and waits: on a line `go` on stdin it becomes the
service (comm `ks-<command>`) and runs it exactly as `kinestream <command> [args]`; on end of
file (its supervisor stops or is gone) it exits. `kinestream run --standby` keeps one per child,
so a service that died is replaced in the time of a Zenoh open, not of a Python start.
"""

from __future__ import annotations

import contextlib
import ctypes
import importlib
import importlib.util
import sys

_PR_SET_NAME = 15


def set_name(name: str) -> None:
    """The process's name as `ps` and /proc/<pid>/comm show it (15 bytes at most)."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_NAME, name.encode()[:15], 0, 0, 0)


def main(argv: list[str]) -> int:
    from services import cli

    if not argv or argv[0] not in cli.COMMANDS:
        print(f"standby: no such command {argv[:1]}", file=sys.stderr)
        return 2
    module = cli.COMMANDS[argv[0]][0]
    importlib.import_module(module)  # the slow part, done now: the command, its service
    service = module.rsplit(".", 1)[0] + ".service"  # services.<svc>.service, imported by run
    if importlib.util.find_spec(service) is not None:
        importlib.import_module(service)
    importlib.import_module("zenoh")
    set_name("ks-standby")
    if sys.stdin.readline().strip() != "go":
        return 0  # end of file: not needed
    set_name(f"ks-{argv[0]}")
    return cli.main(argv)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
