"""Zenoh session settings in one place, and the one helper that turns them into a zenoh.Config.

Embedded default: peer mode, listening on an ephemeral loopback port and connecting to the
local anchor `tcp/127.0.0.1:7447` (hosted by `kinestream run`/`demo`, or any peer or router
that listens there), multicast scouting off. Peers learn each other's endpoints by gossip and
connect directly, so traffic does not depend on the anchor once they have met.
Client/router modes and a full Zenoh JSON5 file (TLS, access control) are settings.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import ClassVar, Literal

from pydantic_settings import SettingsConfigDict

from runtime.settings import EnvList, LayeredSettings

DEFAULT_ANCHOR = "tcp/127.0.0.1:7447"


class ZenohSettings(LayeredSettings):
    model_config = SettingsConfigDict(env_prefix="KINESTREAM_ZENOH_", extra="forbid", frozen=True)
    section: ClassVar[str] = "zenoh"

    mode: Literal["peer", "client", "router"] = "peer"
    connect: EnvList = [DEFAULT_ANCHOR]
    listen: EnvList = ["tcp/127.0.0.1:0"]
    multicast_scouting: bool = False
    # A Zenoh JSON5 file (TLS, access control, ...): what it sets wins; the fields above fill
    # only what it leaves unset.
    config_file: Path | None = None


def zenoh_config(settings: ZenohSettings):  # -> zenoh.Config
    """The session's zenoh.Config: the JSON5 file if any, then the settings for each of mode,
    endpoints and multicast scouting that the file leaves at Zenoh's default (a file that says
    `mode: "client"` or lists its endpoints is not overwritten by a flag or a default)."""
    import zenoh

    default = zenoh.Config()
    if settings.config_file is not None:
        conf = zenoh.Config.from_file(str(settings.config_file))
    else:
        conf = zenoh.Config()

    def unset(path: str) -> bool:
        # Unset reads back as Zenoh's default (null, [] or the per-mode table).
        return json.loads(conf.get_json(path)) == json.loads(default.get_json(path))

    if unset("mode"):
        conf.insert_json5("mode", json.dumps(settings.mode))
    mode = json.loads(conf.get_json("mode"))
    if unset("connect/endpoints"):
        conf.insert_json5("connect/endpoints", json.dumps(settings.connect))
    if unset("listen/endpoints"):
        # A client accepts no connections unless told to: the peer default (a loopback port)
        # is not for it.
        told = "listen" in settings.model_fields_set
        listen = [] if mode == "client" and not told else settings.listen
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    if unset("scouting/multicast/enabled"):
        conf.insert_json5("scouting/multicast/enabled", json.dumps(settings.multicast_scouting))
    return conf


def open_session(settings: ZenohSettings | None = None):  # -> zenoh.Session
    """Open a Zenoh session from settings (default: the embedded loopback peer)."""
    import zenoh

    zenoh.try_init_log_from_env()
    return zenoh.open(zenoh_config(settings or ZenohSettings()))


def declare_publisher(session, key: str):  # -> zenoh.Publisher
    """A publisher with its stream kind's congestion policy: live data and control messages
    wait for room (the recorder must get every sample it records; a slow consumer slows its
    producer, and overload shows as counted queue drops upstream), health reports are dropped
    when a link is full (the next one comes within a second)."""
    import zenoh

    parts = key.split("/")
    drop = len(parts) > 2 and parts[2] == "health"
    cc = zenoh.CongestionControl.DROP if drop else zenoh.CongestionControl.BLOCK
    return session.declare_publisher(key, congestion_control=cc)


def open_when_reachable(conf, *, stop, log, retry_s: float = 1.0):  # -> zenoh.Session | None
    """`zenoh.open`, again every `retry_s` while the router cannot be reached (a client that
    starts before its router, or a WAN down at start); None if `stop` (an Event) is set first."""
    import zenoh

    warned = False
    while not stop.is_set():
        try:
            return zenoh.open(conf)
        except zenoh.ZError as err:
            if not warned:
                log.warning(
                    "cannot reach the Zenoh router yet (%s); trying every %g s", err, retry_s
                )
                warned = True
        stop.wait(retry_s)
    return None


def ask(
    session, key: str, *, payload: bytes | None = None, timeout_s: float, every: bool = False
) -> list:  # -> list[zenoh.Reply]
    """The replies to a query on `key`, asked again every 0.2 s until some come or `timeout_s`
    is up (a fresh session learns the queryables' routes shortly after it opens, and a get that
    finds none returns at once). `every`: each queryable answers (QueryTarget.ALL, no
    consolidation), not only the nearest."""
    import zenoh

    kw = (
        {"target": zenoh.QueryTarget.ALL, "consolidation": zenoh.ConsolidationMode.NONE}
        if every
        else {}
    )
    deadline = time.monotonic() + timeout_s
    while True:
        left = deadline - time.monotonic()
        replies = list(session.get(key, payload=payload, timeout=max(0.1, left), **kw))
        if replies or time.monotonic() >= deadline:
            return replies
        time.sleep(0.2)
