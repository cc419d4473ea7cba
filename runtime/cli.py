"""Command-line flags shared by every `kinestream` subcommand (clinic file and Zenoh session)."""

from __future__ import annotations

import argparse
import faulthandler
import logging
import signal
import threading
from typing import Any

from runtime.settings import load_settings
from runtime.transport import ZenohSettings


def add_common_arguments(p: argparse.ArgumentParser, *, config: bool = True) -> None:
    if config:
        p.add_argument("--config", "-c", help="clinic configuration file (TOML)")
    g = p.add_argument_group("zenoh (env KINESTREAM_ZENOH_*)")
    g.add_argument("--mode", choices=["peer", "client", "router"], help="Zenoh mode (default peer)")
    g.add_argument("--connect", action="append", help="Zenoh endpoint to connect to (repeatable)")
    g.add_argument("--listen", action="append", help="Zenoh endpoint to listen on (repeatable)")
    g.add_argument("--zenoh-config", help="Zenoh JSON5 config file (TLS, access control, ...)")
    p.add_argument("--log-level", default="INFO", help="DEBUG, INFO, WARNING, ERROR")


def zenoh_settings(args: argparse.Namespace) -> ZenohSettings:
    return load_settings(
        ZenohSettings,
        config=getattr(args, "config", None),
        mode=args.mode,
        connect=args.connect,
        listen=args.listen,
        config_file=args.zenoh_config,
    )


def setup_logging(args: argparse.Namespace) -> None:
    logging.basicConfig(
        level=getattr(logging, str(args.log_level).upper(), logging.INFO),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )


def flags(args: argparse.Namespace, *names: str) -> dict[str, Any]:
    """The given argparse values as settings keyword arguments (dashes to underscores)."""
    return {n: getattr(args, n, None) for n in names}


def stop_on_signals(*, grace_s: float = 5.0) -> threading.Event:
    """An event that SIGINT and SIGTERM set; call from the main thread before any work.

    From the first signal the process has `grace_s` to finish: past that, every thread's
    traceback goes to stderr and the process exits with 1. A shutdown must never hang (a
    Zenoh close that did not return was seen once in CI); the traceback says where it was.
    SIGUSR1 dumps the tracebacks at any time, even with the interpreter stuck in native code.
    """
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        if not stop.is_set():
            faulthandler.dump_traceback_later(grace_s, exit=True)
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)
    return stop
