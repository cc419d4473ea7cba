"""Helpers for whole-pipeline tests: a simulated clinic, `kinestream run`, and taps on Zenoh."""

from __future__ import annotations

import os
import subprocess
import threading
from pathlib import Path

import numpy as np

from recording.reader import RecordedSession
from schemas import keys
from schemas.batches import ORIENTATION
from schemas.config import load_clinic_config
from schemas.messages import (
    FusionHealth,
    IngestHealth,
    KinematicsHealth,
    RecorderHealth,
    from_bytes,
)
from tests.conftest import cli, free_port, kinestream, stop, wait_for

SERVICES = ("ingest", "fusion", "kinematics", "recorder")
# What moves while data flows through a stage (its health counters); the recorder's queue.
FLOW = {
    "ingest": (IngestHealth, ("datagrams", "records")),
    "fusion": (FusionHealth, ("samples_in", "samples_out")),
    "kinematics": (KinematicsHealth, ("segments_in", "angles_out")),
    "recorder": (RecorderHealth, ("queue",)),  # `received` counts the others' health too
}


class Tap:
    """Every (key, payload) published on a key expression, in arrival order."""

    def __init__(self, session, key_expr: str) -> None:
        self.items: list[tuple[str, bytes]] = []
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(key_expr, self._on)

    def _on(self, sample) -> None:
        with self._lock:
            self.items.append((str(sample.key_expr), sample.payload.to_bytes()))

    def snapshot(self) -> list[tuple[str, bytes]]:
        with self._lock:
            return list(self.items)

    def services(self) -> set[str]:
        return {keys.parse(k)["service"] for k, _ in self.snapshot() if "/health/" in k}

    def reports(self, service: str, model, *, since: int = 0) -> dict[str, list]:
        """instance -> `service`'s health reports (decoded), from tapped item `since` on."""
        out: dict[str, list] = {}
        for k, payload in self.snapshot()[since:]:
            p = keys.parse(k)
            if p.get("service") == service:
                out.setdefault(p["instance"], []).append(from_bytes(model, payload))
        return out


class Clinic:
    """A simulated clinic (clinic file from the simulator) and its `kinestream run`."""

    def __init__(
        self, tmp: Path, *, site: str, units: int = 2, seed: int = 3, env: dict | None = None
    ) -> None:
        self.tmp, self.site, self.units, self.seed = tmp, site, units, seed
        self.env = {**os.environ, **(env or {})}
        self.udp = free_port(kind=2)  # SOCK_DGRAM
        self.config = tmp / f"{site}.toml"
        self.data = tmp / "data"
        res = cli(*self.sim_args(), "--write-config", str(self.config), "--dry-run")
        assert res.returncode == 0, res.stdout + res.stderr
        self.clinic = load_clinic_config(self.config)
        self.run: subprocess.Popen | None = None

    def sim_args(self, *extra: str) -> list[str]:
        return [
            "simulate", "--units", str(self.units), "--seed", str(self.seed),
            "--port", str(self.udp), "--site", self.site, *extra,
        ]  # fmt: skip

    def start(self, anchor: str, *extra: str) -> subprocess.Popen:
        self.run = kinestream(
            ["run", "--config", str(self.config), "--data", str(self.data),
             "--connect", anchor, "--log-level", "WARNING", *extra],
            env=self.env,
        )  # fmt: skip
        return self.run

    def alive(self) -> bool:
        """True while the run goes on (or was not started); once it has exited, an assertion
        that shows its output (a wait stops at once rather than at its deadline)."""
        assert self.run is None or self.run.poll() is None, self.run.communicate()[0]
        return True

    def wait_ready(self, health: Tap, timeout: float = 40.0) -> None:
        def up() -> bool:
            return self.alive() and set(SERVICES) <= health.services()

        assert wait_for(up, timeout, 0.1), f"services not up: {sorted(health.services())}"

    def wait_drained(self, health: Tap, timeout: float = 60.0) -> None:
        """Once the input has stopped: until every ingest, fusion, kinematics and recorder
        process has reported the same flow counters twice running, the recorder's queue empty
        (nothing is in flight between them any more)."""

        def still(service: str) -> bool:
            model, fields = FLOW[service]
            by_instance = health.reports(service, model, since=start)
            return bool(by_instance) and all(
                len(r) >= 2
                and [getattr(r[-1], f) for f in fields] == [getattr(r[-2], f) for f in fields]
                and getattr(r[-1], "queue", 0) == 0
                for r in by_instance.values()
            )

        start = len(health.snapshot())
        wait_for(
            lambda: self.alive() and all(still(s) for s in FLOW),
            timeout,
            0.1,
            what="the pipeline drained",
        )

    def wait_closed(self, health: Tap, *, since: int, timeout: float = 30.0) -> None:
        """Until every recorder reports, after tapped item `since`, no open session (the
        files of the sessions stopped before are closed)."""

        def closed() -> bool:
            by_instance = health.reports("recorder", RecorderHealth, since=since)
            return bool(by_instance) and all(r[-1].open_sessions == 0 for r in by_instance.values())

        wait_for(closed, timeout, 0.1, what="the recorder closed its sessions")

    def recordings(self) -> list[Path]:
        return sorted(self.data.glob(f"{self.site}/*/*.mcap"))


def record_simulated_session(
    tmp: Path, *, site: str, seed: int, duration_s: float, timeout_s: float, extra=()
) -> tuple[list[Path], Path, Path]:
    """One simulated right arm (unit `imocap-sim00`, bed-1) sent for `duration_s` through
    `kinestream run` on loopback until the simulator ends (`extra`: more simulator flags), then
    the run stopped; returns bed-1's recordings, the simulator's truth (.npz) and its Motive
    take (.csv)."""
    port = free_port(kind=2)  # SOCK_DGRAM
    cfg, truth, take, data = (tmp / n for n in ("clinic.toml", "t.npz", "m.csv", "data"))
    res = cli(
        "simulate", "--dry-run", "--units", "1", "--arms", "right", "--port", str(port),
        "--write-config", str(cfg), "--site", site,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    anchor = f"tcp/127.0.0.1:{free_port()}"  # never the default 7447 of a real clinic
    run = kinestream(["run", "--config", str(cfg), "--data", str(data), "--connect", anchor])
    try:
        sim = cli(
            "simulate", "--units", "1", "--arms", "right", "--port", str(port),
            "--seed", str(seed), "--duration", f"{duration_s:g}", "--truth", str(truth),
            "--motive", str(take), *extra,
            timeout=timeout_s,
        )  # fmt: skip
        assert sim.returncode == 0, sim.stderr
    finally:
        stop(run, timeout=60)
    return sorted(data.glob(f"{site}/bed-1/*.mcap")), truth, take


def true_seconds(rec: RecordedSession, t_ns, z, *, unit: str = "imocap-sim00") -> np.ndarray:
    """Session times `t_ns` of a recording as the simulator's true seconds: back to the unit
    clock through the file's own orientation batches (t_ns -> t_us), then the truth's
    (t_us -> t_s) of `unit` in `z` (the loaded truth file)."""
    orient = rec.batch_arrays(ORIENTATION)
    assert orient, "the recording holds no orientation batches to map times to the truth"
    o = np.concatenate(list(orient.values()))
    order = np.argsort(o["t_ns"], kind="stable")
    us = np.interp(t_ns, o["t_ns"][order], o["t_us"][order].astype(np.float64))
    return np.interp(us, z[f"{unit}/t_us"].astype(np.float64), z[f"{unit}/t_s"])
