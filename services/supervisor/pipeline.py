"""The clinic pipeline: an anchor Zenoh peer plus ingest, fusion, kinematics and recorder."""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path

from runtime.transport import DEFAULT_ANCHOR, ZenohSettings, open_session
from services.supervisor.children import Child, stop_stage

log = logging.getLogger("kinestream.run")
# (service, s): the order and backstop timeouts of `Pipeline.stop`.
STOP_STAGES = (
    ("archive", 12.0), ("console", 5.0), ("ingest", 8.0), ("fusion", 8.0), ("kinematics", 8.0),
    ("recorder", 25.0),
)  # fmt: skip
# What a supervisor allows itself to stop, all stages included.
STOP_GRACE_S = sum(t + 2.0 for _, t in STOP_STAGES) + 5.0


def _env(zenoh: ZenohSettings, extra: dict[str, str]) -> dict[str, str]:
    env = dict(os.environ)
    env["KINESTREAM_ZENOH_MODE"] = "client" if zenoh.mode == "client" else "peer"
    env["KINESTREAM_ZENOH_CONNECT"] = ",".join(zenoh.connect)
    env["KINESTREAM_ZENOH_LISTEN"] = "tcp/127.0.0.1:0" if zenoh.mode != "client" else ""
    if zenoh.config_file is not None:
        env["KINESTREAM_ZENOH_CONFIG_FILE"] = str(zenoh.config_file)
    env["PYTHONUNBUFFERED"] = "1"
    env.update(extra)
    return env


@dataclass(frozen=True)
class Workers:
    """Processes per stage: each shares its stage's work (ingest: senders, by SO_REUSEPORT;
    the others: beds, by `runtime.settings.worker_of`)."""

    ingest: int = 1
    fusion: int = 1
    kinematics: int = 1
    recorder: int = 1

    @classmethod
    def auto(cls, cores: int | None = None) -> Workers:
        """One worker of each stage per two cores: every stage is busy under load (measured:
        docs/benchmarks.md) and each worker is one Python thread of work."""
        n = max(1, (cores or os.cpu_count() or 1) // 2)
        return cls(ingest=n, fusion=n, kinematics=n, recorder=n)


class Pipeline:
    """Starts every service as its own process and keeps them running until `stop()`.

    config: clinic TOML; data: recording directory; zenoh: how the children reach each other
    (default: this process hosts the anchor peer on tcp/127.0.0.1:7447); workers: processes per
    stage; console: also run the clinic console (`kinestream console`, on `console_port`);
    archive: also run the archive's sender (`kinestream archive` on `data`, docs/cloud.md).
    """

    def __init__(
        self,
        *,
        config: Path,
        data: Path,
        zenoh: ZenohSettings,
        workers: Workers = Workers(),
        console: bool = True,
        console_port: int | None = None,
        archive: bool = False,
        host_anchor: bool | None = None,
        log_level: str = "INFO",
        standby: bool = False,
    ) -> None:
        self.config, self.data, self.zenoh = Path(config), Path(data), zenoh
        if host_anchor is None:
            # Peer mode on loopback: host the meeting point unless someone already listens there.
            host_anchor = (
                zenoh.mode == "peer"
                and bool(zenoh.connect)
                and (zenoh.connect[0].startswith("tcp/127.0.0.1:"))
            )
        # The anchor is where the children meet: the first endpoint they connect to.
        self.host_anchor = host_anchor
        self.anchor_endpoint = zenoh.connect[0] if zenoh.connect else DEFAULT_ANCHOR
        self._anchor = None
        cfg = ["--config", str(self.config), "--log-level", log_level]
        self.children: list[Child] = []

        def add(service: str, n: int, argv: list[str], extra: dict[str, str]) -> None:
            prefix = f"KINESTREAM_{service.upper()}_"
            for w in range(n):
                wenv = {f"{prefix}INSTANCE": str(w), **extra}
                if service != "ingest":
                    wenv |= {f"{prefix}WORKERS": str(n), f"{prefix}WORKER": str(w)}
                elif n > 1:
                    wenv[f"{prefix}REUSE_PORT"] = "1"
                name = f"{service}-{w}" if n > 1 or service in ("fusion", "kinematics") else service
                child = Child(name, [service, *argv], _env(zenoh, wenv), standby=standby)
                self.children.append(child)

        add("ingest", workers.ingest, cfg, {})
        # A restarted fusion picks its beds' calibrations back up (services/fusion/state.py).
        add(
            "fusion",
            workers.fusion,
            cfg,
            {"KINESTREAM_FUSION_STATE_DIR": str(self.data / ".state")},
        )
        add("kinematics", workers.kinematics, cfg, {})
        add("recorder", workers.recorder, [*cfg, "--data-dir", str(self.data)], {})
        if console:  # the clinic console's port: its own setting unless given here
            port = [] if console_port is None else ["--port", str(console_port)]
            add("console", 1, [*cfg, "--data", str(self.data), *port], {})
        if archive:  # closed sessions to the cloud; its own KINESTREAM_ARCHIVE_* settings
            add("archive", 1, [*cfg, "--data-dir", str(self.data)], {})

    def start(self) -> None:
        if self.host_anchor:
            listen = ZenohSettings(listen=[self.anchor_endpoint], connect=[])
            try:
                self._anchor = open_session(listen)
            except Exception as err:  # zenoh raises ZError for a port in use
                # Someone (a router, another peer) already listens there: meet the children there.
                log.info("using the existing Zenoh endpoint %s (%s)", self.anchor_endpoint, err)
        self.data.mkdir(parents=True, exist_ok=True)
        for c in self.children:
            c.start()

    def poll(self) -> None:
        now = time.monotonic()
        for c in self.children:
            c.poll(now)

    def child(self, name: str) -> Child:
        return next(c for c in self.children if c.name == name)

    def stop(self) -> None:
        # Stage by stage, sources first, so that the recorder sees the last data before it
        # closes its files. Each service exits by itself within its grace (5 s, recorder 20 s:
        # runtime.cli.stop_on_signals); the stage timeouts are a backstop above those.
        for prefix, timeout_s in STOP_STAGES:
            stop_stage(
                [c for c in self.children if c.name.split("-")[0] == prefix], timeout_s=timeout_s
            )
        if self._anchor is not None:
            self._anchor.close()
            self._anchor = None
