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
from schemas import keys
from schemas.batches import IMU, JOINT, SEGMENT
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
    ap.add_argument("--beds", type=int, default=10)
    ap.add_argument("--seconds", type=float, default=6.0, help="seconds of session per bed")
    ap.add_argument("--batch", type=int, default=8, help="samples per batch")
    ap.add_argument("--repeat", type=int, default=3, help="best of N runs (CPU time)")
    ap.add_argument("--zenoh", action="store_true", help="also: a real recorder process via Zenoh")
    a = ap.parse_args()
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
