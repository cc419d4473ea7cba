"""Command-line flags shared by every `kinestream` subcommand (clinic file and Zenoh session)."""

from __future__ import annotations

import argparse
import logging
from typing import Any

from schemas.settings import load_settings
from schemas.transport import ZenohSettings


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
