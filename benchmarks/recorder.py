"""Recorder throughput: samples/s into MCAP in one process, against a bare mcap writer loop.

Workload: a clinic of `--beds` beds, each with two raw IMU streams (120 Hz), two segment
streams and one elbow joint (120 Hz), in batches of `--batch` samples, as the services publish
them: per round one raw, one segment and one joint bundle (`schemas.bundles`) holding every
bed's streams, handed over as the Zenoh callback does (data key, payload bytes, receive time;
`Recorder.handle_bundle`). The recorder routes each stream, opens one file per bed, writes
every sample losslessly and derives the viewer channels (Imu + MagneticField per
raw sample, FrameTransform per segment sample, JointState per joint sample).

Baseline (same run, same disk): a bare `mcap.writer.Writer` loop writing exactly the messages
the recorder wrote (read back from its files), pre-encoded, one add_message each, one file.

    python benchmarks/recorder.py [--beds 10] [--seconds 6] [--batch 8]

`--pipeline`: the message mix of `kinestream run` at clinic scale instead (issue 9; default 250
beds x 2 sensors x 120 Hz = 60,000 raw samples/s): every 20 ms one raw, one orientation, one
segment and one joint bundle holding every bed's streams with 2 or 3 samples each (2.4 on
average, as ingest's 20 ms window gives), and every second each service's health (ingest's
listing every sensor, so every bed's file gets it) and one Analytics per bed. The recorder runs
on a simulated clock (ticks every 50 ms of session time, chunks every 0.5 s, viewer channels at
30 Hz as by default); printed: CPU µs per raw sample and the ratio to the bare loop writing the
same messages.

    python benchmarks/recorder.py --pipeline [--beds 250] [--seconds 4] [--repeat 3] [--topics]

`--topics` also prints, for the first bed's file of the last run, each topic's share of the
message bytes (record heads included: what the chunks compress) and of the file, and the size
of each health report as published and as that bed's file holds it (services/recorder/
bed_health.py: only the bed's own entries).
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
from mcap.writer import CompressionType, Writer

from recording.reader import scan
from schemas import bundles, keys
from schemas.batches import IMU, JOINT, ORIENTATION, SEGMENT
from schemas.bundles import BundleWriter
from schemas.config import parse_clinic_config
from services.recorder.recorder import Recorder
from services.recorder.settings import RecorderSettings

SITE = "bench"
RATE = 120.0


def workload(
    beds: int, seconds: float, batch: int
) -> tuple[list[tuple[str, bytes, int]], int, int]:
    """Pre-encoded bundles in arrival order; returns them, the sample and the stream-batch
    counts."""
    rng = np.random.default_rng(0)
    t0 = time.time_ns()
    dt = int(1e9 / RATE)
    n_batches = int(seconds * RATE / batch)
    out: list[tuple[str, bytes, int]] = []
    samples = streams = 0
    for b in range(n_batches):
        t = t0 + (b * batch + np.arange(batch, dtype=np.int64)) * dt
        raw, segs, joints = BundleWriter(), BundleWriter(), BundleWriter()
        for bed in range(beds):
            unit = f"u{bed}"
            for sensor in (0, 1):
                a = IMU.empty(batch)
                a["t_us"], a["t_host_ns"], a["seq"] = (t - t0) // 1000, t, b * batch
                a["acc"], a["gyr"] = rng.normal(size=(batch, 3)), rng.normal(size=(batch, 3))
                a["mag"] = rng.normal(scale=30, size=(batch, 3))
                raw.add(IMU, unit, str(sensor), a)
            for seg in ("right_upper_arm", "right_forearm"):
                s = SEGMENT.empty(batch)
                s["t_ns"] = t
                q = rng.normal(size=(batch, 4))
                s["quat"] = q / np.linalg.norm(q, axis=1, keepdims=True)
                segs.add(SEGMENT, f"bed-{bed}", seg, s)
            j = JOINT.empty(batch)
            j["t_ns"], j["angles"] = t, rng.normal(size=(batch, 3))
            joints.add(JOINT, f"bed-{bed}", "right_elbow", j)
            samples += 5 * batch
            streams += 5
        for stage, w in (("raw", raw), ("segment", segs), ("joint", joints)):
            out.append((keys.data(SITE, stage, "0"), w.finish(), int(t[-1])))
    return out, samples, streams


def clinic(beds: int):
    return parse_clinic_config(
        {
            "site": SITE,
            "beds": [
                {
                    "id": f"bed-{i}",
                    "patient": f"p{i}",
                    "sensors": [
                        {"unit": f"u{i}", "sensor": 0, "segment": "right_upper_arm"},
                        {"unit": f"u{i}", "sensor": 1, "segment": "right_forearm"},
                    ],
                }
                for i in range(beds)
            ],
        }
    )


def pipeline_workload(
    beds: int, seconds: float, *, t0_ns: int | None = None
) -> tuple[list[tuple[str, bytes, int]], int]:
    """The pipeline's mix (see the module doc) in arrival order, with the simulated receive
    time in ns, from `t0_ns` (default: now); returns it and the raw sample count."""
    from schemas.messages import (
        Analytics,
        FusionHealth,
        IngestHealth,
        KinematicsHealth,
        MotionAnalytics,
        SensorCounters,
    )

    rng = np.random.default_rng(0)
    t0 = time.time_ns() if t0_ns is None else t0_ns
    dt = int(1e9 / RATE)
    out: list[tuple[str, bytes, int]] = []
    raw_samples = 0
    k = 0  # samples so far per stream
    segs = ("right_upper_arm", "right_forearm")
    for p in range(int(seconds / 0.02)):
        n = 3 if p % 5 in (1, 3) else 2  # 2.4 per 20 ms on average: 120 Hz
        t = t0 + (k + np.arange(n, dtype=np.int64)) * dt
        recv = int(t[-1]) + 2_000_000
        w = {st: BundleWriter() for st in ("raw", "orientation", "segment", "joint")}
        for bed in range(beds):
            for sensor in (0, 1):
                a = IMU.empty(n)
                a["t_us"], a["t_host_ns"], a["seq"] = (t - t0) // 1000, t, k + np.arange(n)
                a["acc"], a["gyr"] = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
                a["mag"] = rng.normal(scale=30, size=(n, 3))
                w["raw"].add(IMU, f"u{bed}", str(sensor), a)
                o = ORIENTATION.empty(n)
                o["t_us"], o["t_ns"] = (t - t0) // 1000, t
                q = rng.normal(size=(n, 4))
                o["quat"] = q / np.linalg.norm(q, axis=1, keepdims=True)
                w["orientation"].add(ORIENTATION, f"u{bed}", str(sensor), o)
                s = SEGMENT.empty(n)
                s["t_ns"], s["quat"] = t, o["quat"]
                w["segment"].add(SEGMENT, f"bed-{bed}", segs[sensor], s)
            j = JOINT.empty(n)
            j["t_ns"], j["angles"] = t, rng.normal(size=(n, 3))
            w["joint"].add(JOINT, f"bed-{bed}", "right_elbow", j)
        raw_samples += 2 * beds * n
        k += n
        for i, (stage, bw) in enumerate(w.items()):
            out.append((keys.data(SITE, stage, "0"), bw.finish(), recv + i * 1_000_000))
        if p % 50 == 25:  # once a second: health of every service, analytics of every bed
            now = int(t[-1])
            sensors = [
                SensorCounters(unit=f"u{b}", sensor=s, kind="R", received=k, last_t_us=k * 8333)
                for b in range(beds)
                for s in (0, 1)
            ]
            msgs = [
                (
                    keys.health(SITE, "ingest", "0"),
                    IngestHealth(
                        site=SITE,
                        instance="0",
                        t_ns=now,
                        uptime_s=p * 0.02,
                        datagrams=k * beds,
                        records=2 * k * beds,
                        rejected={},
                        oversize_datagrams=0,
                        sensors=sensors,
                    ),
                ),
                (
                    keys.health(SITE, "fusion", "0"),
                    FusionHealth(
                        site=SITE,
                        instance="0",
                        t_ns=now,
                        samples_in=2 * k * beds,
                        samples_out=2 * k * beds,
                        unassigned=0,
                        resyncs=0,
                        resets=0,
                        late_dropped=0,
                        decode_errors=0,
                        sensors=2 * beds,
                    ),
                ),
                (
                    keys.health(SITE, "kinematics", "0"),
                    KinematicsHealth(
                        site=SITE,
                        instance="0",
                        t_ns=now,
                        segments_in=2 * k * beds,
                        angles_out=k * beds,
                        stale_skipped=0,
                        decode_errors=0,
                        beds=beds,
                        calibration_grades={f"bed-{b}/right_elbow": "good" for b in range(beds)},
                    ),
                ),
            ]
            for b in range(beds):
                motions = [
                    MotionAnalytics(
                        column=f"right_elbow_{c}_deg",
                        min_deg=-10.0 - i,
                        max_deg=120.0 + i,
                        peak_velocity_deg_s=200.0 + i,
                    )
                    for i, c in enumerate(("flexion", "pronation"))
                ]
                a = Analytics(site=SITE, bed=f"bed-{b}", t_ns=now, joint="right_elbow",
                              motions=motions)  # fmt: skip
                msgs.append((keys.bed_analytics(SITE, f"bed-{b}"), a))
            out += [(key, m.to_bytes(), recv + 5_000_000) for key, m in msgs]
    return out, raw_samples


def run_pipeline(
    msgs, cfg, data: Path, *, warm_s: float = 1.0
) -> tuple[dict[str, float], int, list]:
    """The recorder on a simulated clock: each message at its receive time, a tick every 50 ms
    of it (as the service loop). Returns the CPU seconds of the steady state (after the first
    `warm_s` of session time, which opens every bed's file, up to the last message: the
    shutdown's closing of every file is left out) by what took them (bundles, JSON messages,
    ticks: flushing chunks and deriving the viewer channels), the raw samples in it, and the
    files."""
    clock = [msgs[0][2] * 1e-9]
    rec = Recorder(RecorderSettings(site=SITE, data_dir=data), config=cfg, mono=lambda: clock[0])
    warm_until = clock[0] + warm_s
    cpu = {"bundles": 0.0, "json": 0.0, "ticks": 0.0}
    samples = 0
    next_tick = clock[0]
    pc = time.process_time
    for k, p, r in msgs:
        clock[0] = r * 1e-9
        steady = clock[0] >= warm_until
        parts = k.split("/")  # kinestream/<site>/data/<stage>/<instance>, as intake.py
        c = pc()
        if len(parts) == 5 and parts[2] == "data":
            rec.handle_bundle(parts[3], p, r)
            what = "bundles"
        else:
            rec.handle(k, p, r)
            what = "json"
        if steady:
            cpu[what] += pc() - c
            if parts[-2] == "raw":
                samples += sum(s.n for s in bundles.iter_raw(p))
        if clock[0] >= next_tick:
            c = pc()
            rec.tick()
            next_tick = clock[0] + 0.05
            if steady:
                cpu["ticks"] += pc() - c
    rec.close()
    assert not rec.errors, rec.errors
    return cpu, samples, [p for p, _, _ in rec.closed_files]


def pipeline_main(a) -> None:
    msgs, samples = pipeline_workload(a.beds, a.seconds)
    cfg = clinic(a.beds)
    root = Path(tempfile.mkdtemp(prefix="ks-bench-"))
    try:
        print(
            f"pipeline mix: {a.beds} beds x 2 sensors x {RATE:g} Hz for {a.seconds:g} s: "
            f"{len(msgs)} messages, {samples} raw samples"
        )
        best = base = float("inf")
        for rep in range(a.repeat):
            data = root / f"run-{rep}"
            cpu, n, files = run_pipeline(msgs, cfg, data)
            base_dt, n_msgs = bare_loop(files, root / f"bare-{rep}.mcap")
            us, base_us = sum(cpu.values()) / n * 1e6, base_dt / samples * 1e6
            best, base = min(best, us), min(base, base_us)
            split = ", ".join(f"{k} {v / n * 1e6:.2f}" for k, v in cpu.items())
            print(f"  run {rep}: {us:.2f} µs CPU per raw sample (steady state: {split}), bare"
                  f" loop {base_us:.2f} µs")  # fmt: skip
            if a.topics and rep == a.repeat - 1:
                print_topics(min(files, key=lambda f: int(f.parent.name.split("-")[1])), msgs)
            shutil.rmtree(data, ignore_errors=True)
            (root / f"bare-{rep}.mcap").unlink()
        print(
            f"recorder: {best:.2f} µs CPU per raw sample (best of {a.repeat}), "
            f"{1e6 / best:,.0f} raw samples/s; {n_msgs:,d} MCAP messages; "
            f"{best / base:.2f}x the bare loop writing them (per raw sample of the whole run)"
        )
    finally:
        shutil.rmtree(root, ignore_errors=True)


def _topic_group(topic: str) -> str:
    """A topic with its unit, sensor, segment and joint left out (`unit/*/imu`)."""
    if "/health/" in topic:
        return "health/" + topic.split("/health/")[1]
    if topic.startswith("/viewer/"):
        return "/viewer/" + topic.split("/")[2]
    if "/unit/" in topic:
        return "unit/*/" + topic.rsplit("/", 1)[1]
    if "/bed/" in topic:
        return "bed/*/" + topic.split("/bed/")[1].split("/")[1]
    return topic


def print_topics(path: Path, msgs) -> None:
    """Each topic group's share of one file's message bytes, and each health report's size
    as published (the last of each) and as this file holds it."""
    import zstandard

    size: dict[str, int] = {}
    count: dict[str, int] = {}
    data: dict[str, list[bytes]] = {}
    written: dict[str, int] = {}
    for _, ch, m in scan(path):
        g = _topic_group(ch.topic)
        size[g] = size.get(g, 0) + len(m.data) + 31  # the Message record's head
        count[g] = count.get(g, 0) + 1
        data.setdefault(g, []).append(m.data)
        if g.startswith("health/"):
            written[g] = len(m.data)
    z = zstandard.ZstdCompressor(level=1)
    packed = {g: len(z.compress(b"".join(v))) for g, v in data.items()}
    total, ztotal = sum(size.values()), sum(packed.values())
    print(f"{path.parent.name}'s file: {path.stat().st_size:,} bytes, messages {total:,} bytes")
    print(f"  {'bytes %':>7s} {'zstd %':>6s} {'bytes':>10s} {'msgs':>6s}  topic   (zstd %: each"
          " topic's messages compressed alone, at level 1)")  # fmt: skip
    for g in sorted(size, key=size.get, reverse=True):
        print(f"  {size[g] / total * 100:7.2f} {packed[g] / ztotal * 100:6.2f} {size[g]:10,d}"
              f" {count[g]:6d}  {g}")  # fmt: skip
    published = {_topic_group(k): len(p) for k, p, _ in msgs if "/health/" in k}
    for g, n in sorted(published.items()):
        print(f"  {g}: {n:,} bytes published, {written.get(g, 0):,} in this file")


def run_recorder(msgs, cfg, data: Path, *, viewer: bool, decimation: int = 1) -> tuple[float, list]:
    st = RecorderSettings(
        site=SITE, data_dir=data, viewer_channels=viewer, imu_viewer_decimation=decimation
    )
    rec = Recorder(st, config=cfg)
    c = time.process_time()
    last = time.perf_counter()
    for i, (k, p, r) in enumerate(msgs):
        rec.handle_bundle(k.split("/")[3], p, r)  # kinestream/<site>/data/<stage>/<instance>
        if i % 64 == 0 and (now := time.perf_counter()) - last >= 0.05:
            rec.tick()  # as the service loop: every 50 ms
            last = now
    rec.close()
    cpu = time.process_time() - c
    assert not rec.errors, rec.errors
    return cpu, [p for p, _, _ in rec.closed_files]


def bare_loop(files: list[Path], out: Path) -> tuple[float, int]:
    """Write every message of `files` with a bare mcap writer loop (pre-read, pre-encoded)."""
    msgs = []
    chans: dict[str, tuple[str, str, str, bytes]] = {}
    for f in files:
        for schema, ch, m in scan(f):
            chans.setdefault(
                ch.topic, (ch.message_encoding, schema.name, schema.encoding, schema.data)
            )
            msgs.append((ch.topic, m.log_time, m.data, m.publish_time))
    c = time.process_time()
    with open(out, "wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD, chunk_size=8 * 1024 * 1024)
        w.start()
        sids: dict[tuple[str, str], int] = {}
        cids: dict[str, int] = {}
        for topic, (enc, sname, senc, sdata) in chans.items():
            sid = sids.get((sname, senc)) or sids.setdefault(
                (sname, senc), w.register_schema(sname, senc, sdata)
            )
            cids[topic] = w.register_channel(topic, enc, sid)
        for topic, lt, data, pt in msgs:
            w.add_message(cids[topic], lt, data, pt)
        w.finish()
    return time.process_time() - c, len(msgs)


def zenoh_run(msgs, beds: int, root: Path, *, publish: bool) -> tuple[float, int]:
    """A real `kinestream recorder` process fed over loopback Zenoh by this process.

    Returns (the recorder's CPU seconds from its rusage, lossless samples it recorded)."""
    import os
    import signal
    import socket
    import subprocess
    import sys

    import zenoh

    from runtime.transport import ZenohSettings, open_session

    with socket.socket() as sock:  # a free loopback port for the anchor
        sock.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{sock.getsockname()[1]}"
    cfg = root / "clinic.toml"
    lines = [f'site = "{SITE}"']
    for i in range(beds):
        lines += ["[[beds]]", f'id = "bed-{i}"', f'patient = "p{i}"', "sensors = ["]
        lines += [f'  {{ unit = "u{i}", sensor = 0, segment = "right_upper_arm" }},']
        lines += [f'  {{ unit = "u{i}", sensor = 1, segment = "right_forearm" }},', "]"]
    cfg.write_text("\n".join(lines) + "\n")
    data = root / ("zenoh-data" if publish else "zenoh-idle")
    env = dict(
        os.environ, KINESTREAM_ZENOH_CONNECT=endpoint, KINESTREAM_ZENOH_LISTEN="tcp/127.0.0.1:0"
    )
    with open_session(ZenohSettings(listen=[endpoint], connect=[])) as session:
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "services.cli",
                "recorder",
                "--config",
                str(cfg),
                "--data-dir",
                str(data),
                "--log-level",
                "WARNING",
            ],
            cwd=Path(__file__).resolve().parents[1],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        pubs = {
            k: session.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK)
            for k in dict.fromkeys(k for k, _, _ in msgs)
        }
        deadline = time.monotonic() + 30
        while not all(p.matching_status.matching for p in pubs.values()):
            if time.monotonic() > deadline:
                raise RuntimeError("the recorder did not subscribe")
            time.sleep(0.05)
        if publish:
            for k, p, _ in msgs:
                pubs[k].put(p)
        time.sleep(1.0)
        proc.send_signal(signal.SIGINT)
        _, _, usage = os.wait4(proc.pid, 0)
        proc.returncode = 0
    recorded = 0
    for f in data.rglob("*.mcap"):
        recorded += sum(
            int.from_bytes(m.data[4:8], "little")  # the batch header's sample count
            for _, ch, m in scan(f)
            if ch.message_encoding == "kinestream.batch.v1"
        )
    return usage.ru_utime + usage.ru_stime, recorded


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--beds", type=int, default=None, help="10 (--pipeline: 250)")
    ap.add_argument("--seconds", type=float, default=None, help="per bed: 6 (--pipeline: 4)")
    ap.add_argument("--batch", type=int, default=8, help="samples per batch")
    ap.add_argument("--repeat", type=int, default=3, help="best of N runs (CPU time)")
    ap.add_argument("--zenoh", action="store_true", help="also: a real recorder process via Zenoh")
    ap.add_argument("--pipeline", action="store_true", help="the pipeline's mix (issue 9)")
    ap.add_argument("--topics", action="store_true", help="--pipeline: bytes per topic, health")
    a = ap.parse_args()
    a.beds = a.beds or (250 if a.pipeline else 10)
    a.seconds = a.seconds or (4.0 if a.pipeline else 6.0)
    if a.pipeline:
        pipeline_main(a)
        return
    msgs, samples, streams = workload(a.beds, a.seconds, a.batch)
    cfg = clinic(a.beds)
    root = Path(tempfile.mkdtemp(prefix="ks-bench-"))
    try:
        print(
            f"workload: {a.beds} beds, {len(msgs)} bundles holding {streams} batches of "
            f"{a.batch}, {samples} samples"
        )
        rows = []
        for label, viewer, dec in (
            ("recorder, lossless only", False, 1),
            ("recorder + viewer channels", True, 1),
            ("recorder + viewer, imu 1/4", True, 4),
        ):
            best = base = float("inf")
            for rep in range(a.repeat):  # best of N: the machine is shared
                data = root / f"run-{len(rows)}-{rep}"
                dt, files = run_recorder(msgs, cfg, data, viewer=viewer, decimation=dec)
                base_dt, n_msgs = bare_loop(files, root / f"bare-{len(rows)}-{rep}.mcap")
                best, base = min(best, dt), min(base, base_dt)
                shutil.rmtree(data, ignore_errors=True)
            rows.append((label, samples / best, n_msgs, n_msgs / base, samples / base, best / base))
        print(
            f"{'configuration':30s} {'samples/s':>11s} {'MCAP msgs':>10s} {'bare msgs/s':>12s}"
            f" {'bare samples/s':>15s} {'time vs bare':>13s}"
        )
        for label, sps, n, bmps, bsps, ratio in rows:
            print(f"{label:30s} {sps:11,.0f} {n:10,d} {bmps:12,.0f} {bsps:15,.0f} {ratio:12.2f}x")
        if a.zenoh:
            idle, _ = zenoh_run(msgs, a.beds, root, publish=False)
            busy, recorded = zenoh_run(msgs, a.beds, root, publish=True)
            print(
                f"kinestream recorder process via Zenoh: {recorded}/{samples} samples recorded,"
                f" {samples / (busy - idle):,.0f} samples/s of recorder CPU"
                f" ({busy:.2f} s CPU, of which {idle:.2f} s start-up and idle)"
            )
        print("CPU seconds, best of --repeat. target: >= 150,000 samples/s;")
        print("'time vs bare' = recorder CPU / bare-loop CPU for the same messages (< 1: faster)")
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
