"""Cloud aggregation: simulated clinics closing sessions, archived and catalogued by a cloud.

    .venv/bin/python -m benchmarks.cloud                    # short default run
    .venv/bin/python -m benchmarks.cloud --clinics 4 --beds 8 --sessions 3 --outage-s 60

`write_session` (also used by the tests) writes a real recording through the recorder's own
`Recorder` class: session metadata, a calibration, ingest health with losses, joint batches
(elbow flexion repetitions) and the analytics, closed with the recorder's summary.
"""

from __future__ import annotations

import contextlib
import os
import time
from pathlib import Path

import numpy as np

from benchmarks._local import best_s, cli, free_port, start, stop_all, wait_until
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
def no_shm_config(directory: str | Path) -> Path:
    """A Zenoh JSON5 file turning shared memory off: Zenoh moves payloads over 3 kB through
    /dev/shm when both ends of a link run on one machine (network namespaces included), which
    would carry the files around an emulated WAN link; separate hosts have no such path."""
    p = Path(directory) / "no-shm.json5"
    p.write_text("{transport: {shared_memory: {enabled: false}}}\n")
    return p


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


# --- the benchmark -----------------------------------------------------------------------------
def _proc(args: list[str], log: Path):
    return start(args, log, env=dict(os.environ, PYTHONUNBUFFERED="1"))


def _router(log: Path, port: int, *more: str):
    """A router listening on loopback `port` (`more`: more flags, e.g. its links), started;
    returned once it listens (its clients and peers then connect at once, not backing off)."""
    p = _proc(["router", "--mode", "router", "--listen", f"tcp/127.0.0.1:{port}", *more], log)
    wait_until(
        lambda: log.exists() and "listening on" in log.read_text(), 30, f"{log.stem} to listen"
    )
    return p


def _pct(xs, q: float) -> float:
    return float(np.percentile(np.asarray(xs), q)) if len(xs) else float("nan")


def query_benchmark(*, rows: int, repeat: int, work: Path) -> dict[str, float]:
    """Median seconds of `Catalogue.query` over `rows` catalogued sessions, and the same query
    without the indexes (a same-run baseline)."""
    import sqlalchemy as sa

    from services.catalogue.db import Catalogue, sessions

    url = f"sqlite:///{work / 'query.sqlite'}"
    cat = Catalogue(url)
    rng = np.random.default_rng(1)
    t0 = 1_780_000_000 * 10**9
    sites = [f"clinic-{i:02d}" for i in range(40)]
    starts = np.sort(rng.integers(t0, t0 + 365 * 86_400 * 10**9, rows))
    recs = [
        {
            "site": sites[i % 40], "bed": f"bed-{i % 12}", "session_id": f"s{i:07d}",
            "sha256": f"{i:064x}", "patient": f"p-{rng.integers(0, rows // 20):05d}",
            "start_ns": int(starts[i]), "end_ns": int(starts[i]) + 1_800 * 10**9,
            "duration_s": 1800.0, "protocol": "flexion_90,flexion_max",
            "calibration_method": "static",
            "calibration_ok": True, "calibration_correction_deg": 3.0,
            "calibration_still_rad_s": 0.02, "samples": 10**6, "lost": 10, "loss_ratio": 1e-5,
            "dropped": 0, "file_size": 20 * 10**6, "end_reason": "stop",
            "summary_source": "kinematics", "software_version": "0.1.0",
            "archive_path": f"{sites[i % 40]}/bed-{i % 12}/s{i:07d}.mcap",
            "archived_ns": int(starts[i]),
        }
        for i in range(rows)
    ]  # fmt: skip
    with cat.engine.begin() as conn:
        conn.execute(sessions.insert(), recs)
    patient = recs[rows // 2]["patient"]
    mid = int(starts[rows // 2])
    week = 7 * 86_400 * 10**9
    cases = {
        "site + one week": dict(site="clinic-07", since_ns=mid, until_ns=mid + week),
        "patient (all time)": dict(patient=patient),
        "one day, every site": dict(since_ns=mid, until_ns=mid + 86_400 * 10**9),
        "newest 1000 (default listing)": dict(limit=1000),
    }

    def timed(kw) -> tuple[float, int]:
        ts, n = [], 0
        for _ in range(repeat):
            t = time.perf_counter()
            n = len(cat.query(with_motions=True, **kw))
            ts.append(time.perf_counter() - t)
        return float(np.median(ts)), n

    out: dict[str, float] = {}
    for name, kw in cases.items():
        out[name], out[f"{name} rows"] = timed(kw)

    # The whole command, process start included, against `kinestream --help` (the same start).
    def wall(*a: str) -> float:
        return best_s(lambda: cli(*a, timeout=120), repeat=5)

    since = time.strftime("%Y-%m-%d", time.gmtime(mid / 1e9))
    out["command"] = wall("sessions", "--catalogue", url, "--site", "clinic-07", "--since", since,
                          "--format", "csv")  # fmt: skip
    out["command baseline"] = wall("sessions", "--help")
    with cat.engine.begin() as conn:  # the baseline: the same queries, no index
        for ix in ("ix_sessions_start", "ix_sessions_site_start", "ix_sessions_patient_start"):
            conn.execute(sa.text(f"DROP INDEX {ix}"))
    for name, kw in cases.items():
        out[f"{name} no index"], _ = timed(kw)
    cat.close()
    return out


def main(argv: list[str] | None = None) -> int:
    import argparse
    import shutil
    import tempfile

    from services.catalogue.db import Catalogue
    from services.catalogue.read import sha256_file as sha256_of

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--clinics", type=int, default=2)
    p.add_argument("--beds", type=int, default=4)
    p.add_argument("--sessions", type=int, default=2, help="sessions per bed in the backlog")
    p.add_argument("--seconds", type=float, default=30.0, help="length of each session")
    p.add_argument("--outage-s", type=float, default=10.0, help="link outage (the issue: 60)")
    p.add_argument("--rate", type=float, default=0, help="WAN bytes/s per clinic (0: no cap)")
    p.add_argument("--rows", type=int, default=100_000, help="catalogue rows for the queries")
    p.add_argument("--scan-every", type=float, default=1.0)
    p.add_argument("--poll-every", type=float, default=1.0)
    args = p.parse_args(argv)
    for name in ("clinics", "beds", "sessions"):
        if getattr(args, name) < 1:
            p.error(f"--{name} must be at least 1")

    work = Path(tempfile.mkdtemp(prefix="kinestream-cloud-bench-"))
    archive = work / "archive"
    logs = work / "logs"
    logs.mkdir()
    procs, links = [], []
    sites = [f"clinic-{chr(ord('a') + i)}" for i in range(args.clinics)]
    data = {s: work / s for s in sites}
    t_base = 1_797_000_000 * 10**9
    n_written = [0]

    def round_of_sessions(k: int) -> list[Path]:
        out = []
        for si, site in enumerate(sites):
            for b in range(args.beds):
                n_written[0] += 1
                out.append(
                    write_session(
                        data[site], site=site, bed=f"bed-{b + 1}", patient=f"p-{si}-{b}",
                        start_ns=t_base + n_written[0] * 10**12, seconds=args.seconds,
                        seed=n_written[0] + 1000 * k,
                    )
                )  # fmt: skip
        return out

    try:
        t = time.perf_counter()
        backlog = [f for k in range(args.sessions) for f in round_of_sessions(k)]
        gen_s = time.perf_counter() - t
        size = sum(f.stat().st_size for f in backlog)
        # baseline: what the disk and the hash do with the same bytes, no network
        t = time.perf_counter()
        for f in backlog:
            shutil.copyfile(f, work / "copy.tmp")
            sha256_of(work / "copy.tmp")
        copy_s = time.perf_counter() - t

        cloud_port = free_port()
        # the routers' link is the WAN: no shared memory across it
        no_shm = ["--zenoh-config", str(no_shm_config(work))]
        procs.append(_router(logs / "cloud-router.log", cloud_port, *no_shm))
        for site in sites:
            link = Link(target_port=cloud_port, rate_bytes_s=args.rate or None)
            links.append(link)
            port = free_port()
            procs.append(
                _router(logs / f"{site}-router.log", port, "--connect", link.endpoint, *no_shm)
            )
            procs.append(_proc(["archive", "--site", site, "--data-dir", str(data[site]),
                                "--mode", "client", "--connect", f"tcp/127.0.0.1:{port}",
                                "--scan-every", str(args.scan_every)],
                               logs / f"{site}-archive.log"))  # fmt: skip
        t_start = time.perf_counter()
        procs.append(_proc(["cloud", "--archive", str(archive), "--mode", "client",
                            "--connect", f"tcp/127.0.0.1:{cloud_port}",
                            "--poll-every", str(args.poll_every)], logs / "cloud.log"))  # fmt: skip
        cat_path = archive / "catalogue.sqlite"

        def catalogued() -> int:
            if not cat_path.exists():
                return 0
            try:
                with Catalogue(f"sqlite:///{cat_path}", create=False) as c:
                    return c.count()
            except Exception:
                return 0

        def confirmed(files) -> bool:
            return all(Path(f"{f}.archived").exists() for f in files)

        wait_until(lambda: catalogued() >= len(backlog) and confirmed(backlog), 600, "the backlog")
        backlog_s = time.perf_counter() - t_start
        with Catalogue(f"sqlite:///{cat_path}", create=False) as c:
            t_arch = sorted(s.archived_ns for s in c.query())
        steady_s = (t_arch[-1] - t_arch[0]) * 1e-9  # first to last catalogued: no start-up

        # live: every bed closes a session at once; lag from close (mtime) to catalogued
        live = round_of_sessions(100)
        wait_until(lambda: confirmed(live), 300, "the live round")

        def lags(files) -> list[float]:
            with Catalogue(f"sqlite:///{cat_path}", create=False) as c:
                got = {s.row.session_id: s.archived_ns for s in c.query()}
            return [(got[f.stem] - f.stat().st_mtime_ns) * 1e-9 for f in files]

        live_lag = lags(live)

        # a link outage of every clinic; sessions keep closing during it
        for link in links:
            link.cut()
        t_cut = time.perf_counter()
        during = round_of_sessions(200)
        time.sleep(max(0.0, args.outage_s - (time.perf_counter() - t_cut)))
        lost_during = sum(Path(f"{f}.archived").exists() for f in during)
        for link in links:
            link.restore()
        catch_up_s = wait_until(lambda: confirmed(during), 600, "catching up after the outage")
        outage_lag = lags(during)
        total = catalogued()
        expected = len(backlog) + len(live) + len(during)
        q = query_benchmark(rows=args.rows, repeat=7, work=work)
    finally:
        stop_all(procs)
        for link in links:
            link.close()

    print(f"clinics {args.clinics} x beds {args.beds}; sessions of {args.seconds:g} s "
          f"({size / len(backlog) / 1e3:.0f} kB each); WAN cap "
          f"{'none' if not args.rate else f'{args.rate / 1e3:g} kB/s'}; scan every "
          f"{args.scan_every:g} s, poll every {args.poll_every:g} s")  # fmt: skip
    print(f"generated {len(backlog)} backlog sessions in {gen_s:.1f} s")
    print(f"backlog: {len(backlog)} sessions, {size / 1e6:.1f} MB archived in {backlog_s:.1f} s "
          "from the cloud's start: "
          f"{len(backlog) / backlog_s:.1f} sessions/s, {size / backlog_s / 1e6:.2f} MB/s "
          f"(copy + sha256 on this disk alone: {size / copy_s / 1e6:.0f} MB/s, ratio "
          f"{(size / backlog_s) / (size / copy_s):.3f})")  # fmt: skip
    n1 = len(backlog) - 1
    if steady_s > 0:
        steady_bytes_s = size * n1 / len(backlog) / steady_s
        print(f"  steady (first to last catalogued): {n1 / steady_s:.1f} sessions/s, "
              f"{steady_bytes_s / 1e6:.2f} MB/s, ratio to copy + sha256 "
              f"{steady_bytes_s / (size / copy_s):.3f}")  # fmt: skip
    else:  # one backlog session (or all catalogued at one instant): no interval to rate
        why = "one backlog session" if n1 < 1 else f"all {len(backlog)} catalogued at one instant"
        print(f"  steady (first to last catalogued): n/a ({why}; a rate needs two at different "
              "times)")  # fmt: skip
    print(
        f"lag close -> catalogued, {len(live)} sessions closing at once: median "
        f"{_pct(live_lag, 50):.2f} s, p95 {_pct(live_lag, 95):.2f} s, max {max(live_lag):.2f} s"
    )
    print(f"outage of {args.outage_s:g} s with {len(during)} sessions closed during it: "
          f"{lost_during} archived during the outage, all {len(during)} catalogued "
          f"{catch_up_s:.1f} s after the link came back; lag median {_pct(outage_lag, 50):.1f} s, "
          f"max {max(outage_lag):.1f} s")  # fmt: skip
    print(
        f"catalogue: {total} rows, expected {expected}: "
        + ("nothing lost, no duplicate" if total == expected else "MISMATCH")
    )
    print(f"kinestream sessions --site --since --format csv over {args.rows} sessions: "
          f"{q['command'] * 1e3:.0f} ms for the whole process (kinestream sessions --help: "
          f"{q['command baseline'] * 1e3:.0f} ms; best of 5)")  # fmt: skip
    print(f"queries over {args.rows} sessions (SQLite, median of 7, with motions):")
    for name in ("site + one week", "patient (all time)", "one day, every site",
                 "newest 1000 (default listing)"):  # fmt: skip
        print(
            f"  {name:32s} {q[name] * 1e3:7.2f} ms ({int(q[name + ' rows'])} rows); "
            f"without indexes {q[name + ' no index'] * 1e3:7.2f} ms"
        )
    shutil.rmtree(work, ignore_errors=True)
    return 0 if total == expected else 1


if __name__ == "__main__":
    import sys

    sys.exit(main())
