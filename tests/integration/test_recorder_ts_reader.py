"""The official TypeScript MCAP reader (@mcap/core, as Foxglove uses it) reads the recorder's
files whole: every message, by the indexes and streamed with CRCs checked, the same as
`recording.reader` sees them.

Needs node and npm: @mcap/core and fzstd (zstd) are installed once into pytest's cache
(skipped where the registry cannot be reached).
"""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from recording.reader import scan
from schemas import keys
from schemas.batches import IMU, JOINT, ORIENTATION, SEGMENT
from schemas.config import parse_clinic_config
from schemas.messages import Analytics, IngestHealth, MotionAnalytics, SensorCounters
from services.recorder.recorder import Recorder
from services.recorder.settings import RecorderSettings
from tests.bundles_support import bundle

pytestmark = pytest.mark.integration

SITE = "ts"
PACKAGES = ["@mcap/core@2.2.2", "fzstd@0.1.1"]
READER = r"""
import { McapIndexedReader, McapStreamReader } from "@mcap/core";
import { decompress } from "fzstd";
import { createHash } from "node:crypto";
import { open, readFile } from "node:fs/promises";
const handlers = { zstd: (buf, size) => decompress(buf, new Uint8Array(Number(size))) };
const sha = (data) => createHash("sha1").update(data).digest("hex");
const out = {};
for (const path of process.argv.slice(2)) {
  const fh = await open(path, "r");
  const readable = {
    size: async () => BigInt((await fh.stat()).size),
    read: async (offset, length) => {
      const b = Buffer.alloc(Number(length));
      await fh.read(b, 0, Number(length), Number(offset));
      return new Uint8Array(b);
    },
  };
  const reader = await McapIndexedReader.Initialize({ readable, decompressHandlers: handlers });
  const indexed = [];
  for await (const m of reader.readMessages()) {
    const ch = reader.channelsById.get(m.channelId);
    const schema = reader.schemasById.get(ch.schemaId);
    indexed.push([ch.topic, schema ? schema.name : "", String(m.logTime), String(m.publishTime),
                  sha(m.data)]);
  }
  const stream = new McapStreamReader({ decompressHandlers: handlers, validateCrcs: true });
  stream.append(new Uint8Array(await readFile(path)));
  const topics = {};
  const streamed = [];
  let rec;
  while ((rec = stream.nextRecord())) {
    if (rec.type === "Channel") topics[rec.id] = rec.topic;
    if (rec.type === "Message") {
      streamed.push([topics[rec.channelId], String(rec.logTime), String(rec.publishTime),
                     sha(rec.data)]);
    }
  }
  out[path] = { indexed, streamed, count: Number(reader.statistics.messageCount) };
  await fh.close();
}
console.log(JSON.stringify(out));
"""


@pytest.fixture(scope="module")
def node_reader(request) -> Path:
    node, npm = shutil.which("node"), shutil.which("npm")
    if node is None or npm is None:
        pytest.skip("node and npm are needed for the TypeScript reader")
    root = Path(request.config.cache.mkdir("mcap-ts"))
    if not (root / "node_modules" / "@mcap" / "core").exists():
        r = subprocess.run(
            [npm, "install", "--no-audit", "--no-fund", "--prefix", str(root), *PACKAGES],
            capture_output=True,
            text=True,
            timeout=300,
        )
        if r.returncode != 0:
            pytest.skip(f"npm could not install {PACKAGES}: {r.stderr[-300:]}")
    script = root / "read.mjs"
    script.write_text(READER)
    return script


def _record(data: Path, *, beds: int, seconds: float) -> list[Path]:
    """The recorder, in process on a simulated clock, fed the pipeline's kinds of message:
    raw, orientation, segment and joint bundles every 20 ms, health and analytics every s."""
    cfg = parse_clinic_config(
        {
            "site": SITE,
            "beds": [
                {
                    "id": f"bed-{b}",
                    "patient": f"p{b}",
                    "sensors": [
                        {"unit": f"u{b}", "sensor": 0, "segment": "right_upper_arm"},
                        {"unit": f"u{b}", "sensor": 1, "segment": "right_forearm"},
                    ],
                }
                for b in range(beds)
            ],
        }
    )
    clock = [1000.0]
    rec = Recorder(RecorderSettings(site=SITE, data_dir=data), config=cfg, mono=lambda: clock[0])
    rng = np.random.default_rng(3)
    t0 = 1_797_566_846_359_831_990
    segs = ("right_upper_arm", "right_forearm")
    k = 0
    for p in range(int(seconds / 0.02)):
        n = 3 if p % 5 in (1, 3) else 2
        t = t0 + (k + np.arange(n, dtype=np.int64)) * 8_333_333
        recv = int(t[-1]) + 2_000_000
        raw, ori, seg, jnt = [], [], [], []
        for b in range(beds):
            for s in (0, 1):
                a = IMU.empty(n)
                a["t_us"], a["t_host_ns"], a["seq"] = (t - t0) // 1000, t, k + np.arange(n)
                a["acc"], a["gyr"], a["mag"] = (rng.normal(size=(n, 3)) for _ in range(3))
                raw.append((IMU, f"u{b}", s, a))
                o = ORIENTATION.empty(n)
                o["t_ns"] = t
                q = rng.normal(size=(n, 4))
                o["quat"] = q / np.linalg.norm(q, axis=1, keepdims=True)
                ori.append((ORIENTATION, f"u{b}", s, o))
                g = SEGMENT.empty(n)
                g["t_ns"], g["quat"] = t, o["quat"]
                seg.append((SEGMENT, f"bed-{b}", segs[s], g))
            j = JOINT.empty(n)
            j["t_ns"], j["angles"] = t, rng.normal(size=(n, 3))
            jnt.append((JOINT, f"bed-{b}", "right_elbow", j))
        for stage, streams in (("raw", raw), ("orientation", ori), ("segment", seg)):
            rec.handle_bundle(stage, bundle(streams), recv)
        rec.handle_bundle("joint", bundle(jnt), recv)
        if p % 50 == 25:
            sensors = [
                SensorCounters(unit=f"u{b}", sensor=s, kind="R", received=k)
                for b in range(beds)
                for s in (0, 1)
            ]
            health = IngestHealth(
                site=SITE, instance="0", t_ns=recv, uptime_s=1.0, datagrams=k, records=k,
                rejected={}, oversize_datagrams=0, sensors=sensors,
            )  # fmt: skip
            rec.handle(keys.health(SITE, "ingest", "0"), health.to_bytes(), recv)
            for b in range(beds):
                motion = MotionAnalytics(
                    column="right_elbow_flexion_deg", min_deg=-1.0, max_deg=90.0,
                    peak_velocity_deg_s=100.0,
                )  # fmt: skip
                a = Analytics(site=SITE, bed=f"bed-{b}", t_ns=recv, joint="right_elbow",
                              motions=[motion])  # fmt: skip
                rec.handle(keys.bed_analytics(SITE, f"bed-{b}"), a.to_bytes(), recv)
        k += n
        clock[0] += 0.02
        if p % 2:
            rec.tick()  # as the service loop (every 50 ms; here 40)
    rec.close()
    assert not rec.errors, rec.errors
    return [p for p, _, _ in rec.closed_files]


def test_the_typescript_reader_reads_every_message_the_python_reader_does(tmp_path, node_reader):
    files = _record(tmp_path / "data", beds=3, seconds=5.0)
    assert len(files) == 3
    r = subprocess.run(
        ["node", str(node_reader), *map(str, files)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=node_reader.parent,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    got = json.loads(r.stdout)
    for f in files:
        want = [
            (ch.topic, schema.name if schema else "", str(m.log_time), str(m.publish_time),
             hashlib.sha1(m.data).hexdigest())
            for schema, ch, m in scan(f)
        ]  # fmt: skip
        topics = {w[0] for w in want}
        # Every kind of channel is there: lossless batches, JSON, the viewer channels.
        assert {t.rsplit("/", 1)[-1] for t in topics} >= {
            "imu", "orientation", "right_upper_arm", "right_forearm", "right_elbow", "0",
            "analytics", "event", "summary", "1",
        }  # fmt: skip
        assert any(t.startswith("/viewer/segment/") for t in topics)
        assert any(t.startswith("/viewer/joint/") for t in topics)
        ts = got[str(f)]
        assert ts["count"] == len(want) > 500
        assert sorted(map(tuple, ts["indexed"])) == sorted(want)
        assert [tuple(m) for m in ts["streamed"]] == [(w[0], *w[2:]) for w in want]
