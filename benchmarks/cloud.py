"""Cloud aggregation: simulated clinics closing sessions, archived and catalogued by a cloud.

    .venv/bin/python -m benchmarks.cloud                    # short default run
    .venv/bin/python -m benchmarks.cloud --clinics 4 --beds 8 --sessions 3 --outage-s 60

`write_session` (also used by the tests) writes a real recording through the recorder's own
`Recorder` class: session metadata, a calibration, ingest health with losses, joint batches
(elbow flexion repetitions) and the analytics, closed with the recorder's summary.
"""

from __future__ import annotations

import contextlib
import time
from pathlib import Path

import numpy as np

from schemas import batches, keys
from schemas.batches import IMU, JOINT
from schemas.config import ClinicConfig
from schemas.messages import (
    Analytics,
    Calibration,
    IngestHealth,
    MotionAnalytics,
    SensorCalibration,
    SensorCounters,
    SessionCommand,
)

_I3 = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


def session_id_at(start_ns: int, seed: int) -> str:
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(start_ns / 1e9))
    return f"{stamp}-{seed % 0xFFFFFF:06x}"


def write_session(
    data_dir: str | Path,
    *,
    site: str,
    bed: str,
    patient: str,
    start_ns: int,
    seconds: float = 4.0,
    rate_hz: float = 50.0,
    rom_deg: float = 90.0,
    reps: int = 3,
    lost: int = 5,
    seed: int = 0,
    torn: bool = False,
) -> Path:
    """One recorded bed session at `<data>/<site>/<bed>/<id>.mcap` (returned). `torn`: the file
    is left as a killed recorder leaves it (no summary, no footer, lock released)."""
    from services.recorder.recorder import Recorder
    from services.recorder.settings import RecorderSettings

    unit = f"u-{bed}"[:32]
    config = ClinicConfig.model_validate(
        {
            "site": site,
            "beds": [
                {
                    "id": bed,
                    "patient": patient,
                    "sensors": [
                        {"unit": unit, "sensor": 0, "segment": "right_upper_arm"},
                        {"unit": unit, "sensor": 1, "segment": "right_forearm"},
                    ],
                }
            ],
        }
    )
    settings = RecorderSettings(site=site, data_dir=Path(data_dir), viewer_channels=False)
    now = [start_ns]
    rec = Recorder(settings, config=config, mono=lambda: now[0] * 1e-9, wall_ns=lambda: now[0])
    sid = session_id_at(start_ns, seed)
    rec.handle(
        keys.session_command(site, bed),
        SessionCommand(action="start", session_id=sid).to_bytes(),
        now[0],
    )

    def health(lost_now: int, t: int) -> bytes:
        return IngestHealth(
            site=site,
            instance="0",
            t_ns=t,
            uptime_s=1.0,
            datagrams=1,
            records=1,
            rejected={},
            oversize_datagrams=0,
            sensors=[
                SensorCounters(unit=unit, sensor=s, kind="R", received=100, lost=lost_now)
                for s in (0, 1)
            ],
        ).to_bytes()

    rec.handle(keys.health(site, "ingest", "0"), health(0, now[0]), now[0])
    cal = Calibration(
        site=site,
        bed=bed,
        t_ns=start_ns + 500_000_000,
        ok=True,
        method="static",
        reference="right_forearm",
        sensors=[
            SensorCalibration(
                unit=unit,
                sensor=s,
                segment=seg,
                mount_nominal=(1.0, 0.0, 0.0, 0.0),
                sensor_to_segment=(1.0, 0.0, 0.0, 0.0),
                correction_deg=2.5 + s,
                acc_mean=(0.0, 9.81, 0.0),
                mag_mean=(20.0, 0.0, -40.0),
                basis=_I3,
                m_matrix=_I3,
                gyr_norm_max=0.02,
                acc_std_max=0.05,
            )
            for s, seg in ((0, "right_upper_arm"), (1, "right_forearm"))
        ],
    )
    rec.handle(keys.bed_calibration(site, bed), cal.to_bytes(), now[0])
    n = int(seconds * rate_hz)
    t = start_ns + (np.arange(n) * (1e9 / rate_hz)).astype(np.int64)
    phase = np.linspace(0.0, reps * 2 * np.pi, n)
    flex = np.radians(rom_deg / 2) * (1 - np.cos(phase))
    samples = np.zeros(n, dtype=JOINT.dtype)
    samples["t_ns"] = t
    samples["angles"][:, 0] = flex
    samples["angles"][:, 1] = np.nan
    samples["angles"][:, 2] = np.radians(10.0) * np.sin(phase)
    raw = np.zeros(n, dtype=IMU.dtype)
    raw["t_host_ns"] = t
    raw["acc"][:, 1] = 9.81
    key = keys.bed_joint(site, bed, "right_elbow")
    raw_keys = [keys.unit_imu(site, unit, s) for s in (0, 1)]
    step = max(1, int(rate_hz // 10))
    for i in range(0, n, step):
        now[0] = int(t[min(i + step, n) - 1])
        for rk in raw_keys:
            rec.handle(rk, batches.encode(IMU, raw[i : i + step]), now[0])
        rec.handle(key, batches.encode(JOINT, samples[i : i + step]), now[0])
        rec.tick()
    if torn:
        s = rec.sessions[bed]
        s.writer.flush()
        s.writer._file.close()  # the process died: no summary, no footer, the lock is gone
        path = s.writer.path
        with open(path, "r+b") as f:  # and the last chunk was half written
            f.truncate(max(64, path.stat().st_size - 7))
        return path
    rec.handle(keys.health(site, "ingest", "0"), health(lost, now[0]), now[0])
    a = Analytics(
        site=site,
        bed=bed,
        t_ns=now[0],
        joint="right_elbow",
        motions=[
            MotionAnalytics(
                column="right_elbow_flexion_deg",
                min_deg=0.0,
                max_deg=float(rom_deg),
                peak_velocity_deg_s=float(np.degrees(np.max(np.abs(np.gradient(flex, t * 1e-9))))),
                counts={"flexion_90": reps},
            ),
            MotionAnalytics(
                column="right_forearm_pronation_deg",
                min_deg=-10.0,
                max_deg=10.0,
                peak_velocity_deg_s=30.0,
                counts={},
            ),
        ],
    )
    rec.handle(keys.bed_analytics(site, bed), a.to_bytes(), now[0])
    now[0] += 1_000_000
    rec.close("stop")
    path, _, _ = rec.closed_files[-1]
    with contextlib.suppress(OSError):
        Path(path).touch()  # a closed file's mtime is the wall clock, like a real one
    return Path(path)


# --- an emulated WAN link ----------------------------------------------------------------------
class Link:
    """A TCP proxy on loopback between two routers that a test or benchmark controls: `cut()`
    drops every connection and refuses new ones until `restore()`; `rate_bytes_s` caps each
    direction (a slow WAN), `delay_s` holds every piece that long (latency)."""

    def __init__(
        self, *, target_port: int, rate_bytes_s: float | None = None, delay_s: float = 0.0
    ):
        import socket
        import threading

        self.target = ("127.0.0.1", target_port)
        self.rate = rate_bytes_s
        self.delay_s = delay_s
        self.up = threading.Event()
        self.up.set()
        self.forwarded = 0
        self.connections = 0
        self._lock = threading.Lock()
        self._socks: set = set()
        self._server = socket.create_server(("127.0.0.1", 0))
        self.port = self._server.getsockname()[1]
        self._closed = False
        threading.Thread(target=self._accept, daemon=True, name=f"link-{self.port}").start()

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    def _accept(self) -> None:
        import socket
        import threading

        while not self._closed:
            try:
                c, _ = self._server.accept()
            except OSError:
                return
            if not self.up.is_set():
                c.close()  # the link is down: nothing gets through
                continue
            try:
                u = socket.create_connection(self.target, timeout=5)
            except OSError:
                c.close()
                continue
            with self._lock:
                self._socks |= {c, u}
                self.connections += 1
            for a, b in ((c, u), (u, c)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    def _pump(self, src, dst) -> None:
        try:
            while self.up.is_set():
                data = src.recv(16384)
                if not data:
                    break
                if self.delay_s:
                    time.sleep(self.delay_s)
                if self.rate:
                    time.sleep(len(data) / self.rate)
                if not self.up.is_set():
                    break
                dst.sendall(data)
                with self._lock:
                    self.forwarded += len(data)
        except OSError:
            pass
        finally:
            self._drop(src)
            self._drop(dst)

    def _drop(self, s) -> None:
        import socket

        with self._lock:
            self._socks.discard(s)
        with contextlib.suppress(OSError):
            s.shutdown(socket.SHUT_RDWR)
        with contextlib.suppress(OSError):
            s.close()

    def cut(self) -> None:
        self.up.clear()
        with self._lock:
            socks = list(self._socks)
        for s in socks:
            self._drop(s)

    def restore(self) -> None:
        self.up.set()

    def close(self) -> None:
        self._closed = True
        self.cut()
        with contextlib.suppress(OSError):
            self._server.close()
