"""Fault run: `kill -9` of each service in turn in the middle of a recorded session (issue 11).

    python benchmarks/faults.py [--beds 50] [--shape arm] [--interval-s 12] [--warmup-s 15]
                                [--keep DIR]

One `kinestream run --config clinic.toml --data DIR --no-console` of N beds (benchmarks/
capacity.py's clinic and pre-encoded sender: 1 unit x 2 sensors x 120 Hz per bed, paced to real
time), with the Zenoh router as a separate process (`kinestream router --listen
tcp/127.0.0.1:<port>`; `run` connects to it and hosts no anchor of its own). Loopback only,
explicit tcp/127.0.0.1 endpoints, no multicast scouting.

After `--warmup-s` (every bed's static calibration heard, or that long), every `--interval-s`
one process gets SIGKILL: ingest, fusion, kinematics, recorder (each comes back under `run`, its
supervisor), then the router (restarted by this script at once, as systemd's
`Restart=always` with `RestartSec=0` would: nothing in kinestream restarts a router). Measured
from outside, per kill:

- back: kill -> the new process exists (a new pid under `run`; the router: restarted) and,
  for a service, its first health report (`kinestream/<site>/health/<service>/0`);
- flows: kill -> the end of the longest gap in the joint angles received live (a Zenoh
  subscriber on every bed's joint bundles), the worst bed; `live hole` is that gap;
- recorded hole: the longest gap in every bed's recorded joint samples (t_ns, every file of
  the bed merged) from halfway since the previous kill (at most 6 s before) to the next kill
  (at most 10 s after), the worst bed and the median; `lost` = that hole less one sample period
  (what a clinician finds missing); `rec queue` the messages the recorder had not written yet
  in its last report before the kill (a recorder killed while behind loses them: they are
  older than the kill);
- files: every MCAP file opened with recording.reader after the stop (torn ones count; the
  restarted recorder's sweep makes a killed recorder's files whole: `recover_every_s` is set
  to 5 s here, 30 s by default).

Targets (issue 11): data flows again within 2 s, each kill loses <= 1 s, every file readable.
The last line is one JSON object with every figure.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import capacity as cap
import numpy as np
from _local import ROOT, free_port

sys.path.insert(0, str(ROOT))

SITE = cap.SITE
TARGETS = ("ingest", "fusion", "kinematics", "recorder", "router")
RATE_HZ = cap.RATE_HZ


class Router:
    """`kinestream router` as its own process (its own process group)."""

    def __init__(self, endpoint: str, log: Path) -> None:
        self.endpoint, self.log = endpoint, log
        self.proc: subprocess.Popen | None = None
        self.start()

    def start(self) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "router", "--listen", self.endpoint,
             "--log-level", "WARNING"],
            cwd=ROOT, stdout=self.log.open("a"), stderr=subprocess.STDOUT,
            start_new_session=True,
        )  # fmt: skip

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                cap.kill_group(self.proc.pid)
                self.proc.wait(timeout=5)


def _pid_of(pipe: cap.Pipeline, name: str, *, not_pid: int | None = None) -> int | None:
    """The live (not zombie) child of `run` running `name`, other than `not_pid`."""
    for p in pipe.refresh():
        if p != not_pid and _running(p) and _name(p) == name:
            return p
    return None


def _name(pid: int) -> str:
    """What a child runs: a standby that took over says so in its comm (`ks-<service>`), an
    idle one is `ks-standby`; a cold start's command line names it (read now: a child seen
    between fork and exec still has the supervisor's)."""
    try:
        comm = Path(f"/proc/{pid}/comm").read_text().strip()
    except OSError:
        return "?"
    if comm.startswith("ks-"):
        return "" if comm == "ks-standby" else comm[3:]
    return cap._service_name(pid)


def _running(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


def _live_arrivals(joints: list[tuple[int, str, bytes]]) -> dict[str, np.ndarray]:
    """bed -> sorted receive wall times (ns) of its joint streams."""
    per: dict[str, list[int]] = {}
    for t_rx, key, payload in joints:
        for bed, _, t in cap.joint_streams(key, payload):
            if len(t):
                per.setdefault(bed, []).append(t_rx)
    return {b: np.sort(np.asarray(v, dtype=np.int64)) for b, v in per.items()}


def _longest_gap(t: np.ndarray, lo: int, hi: int) -> tuple[float, int]:
    """The longest gap (s) between consecutive times in [lo, hi] (ns), and where it ends (ns);
    the window's edges count as samples (no data at all is a gap of the whole window)."""
    w = np.concatenate(([lo], t[(t >= lo) & (t <= hi)], [hi]))
    d = np.diff(w)
    i = int(np.argmax(d))
    return float(d[i]) * 1e-9, int(w[i + 1])


def _read_files(data: Path) -> tuple[dict[str, np.ndarray], dict]:
    """Every bed's recorded joint t_ns (all files merged, unique, sorted) and the files' state."""
    from recording.reader import RecordingError, is_complete

    joints: dict[str, np.ndarray] = {}
    files = {"files": 0, "torn": 0, "unreadable": 0, "incomplete": 0}
    for bed_dir in sorted((data / SITE).glob("*")):
        if not bed_dir.is_dir():
            continue
        try:
            r = cap.read_recordings(bed_dir)
        except RecordingError:
            files["unreadable"] += 1
            continue
        files["files"] += r.files
        files["torn"] += r.torn
        files["incomplete"] += sum(not is_complete(p) for p in bed_dir.glob("*.mcap"))
        parts = [*r.joints.values(), np.zeros(0, np.int64)]
        joints[bed_dir.name] = np.unique(np.concatenate(parts))
    return joints, files


def run(a) -> dict:
    shape = cap.make_shape(a.shape)
    root = Path(a.keep) if a.keep else Path(tempfile.mkdtemp(prefix="kinestream-faults-"))
    root.mkdir(parents=True, exist_ok=True)
    udp, router_port = free_port(socket.SOCK_DGRAM), free_port()
    endpoint = f"tcp/127.0.0.1:{router_port}"
    clinic = root / "clinic.toml"
    clinic.write_text(cap.clinic_toml(shape, a.beds, port=udp))
    wire = cap.build_wire(shape, a.beds, cycle_s=10, n_patterns=8, seed=a.beds)
    cap.save_wire(wire, root / "wire.npz")
    seconds = a.warmup_s + a.interval_s * len(TARGETS) + a.tail_s
    # The restarted recorder's sweep makes the killed one's files whole within the run.
    os.environ["KINESTREAM_RECORDER_RECOVER_EVERY_S"] = "5"
    data = root / "data"
    print(
        f"== faults: {a.beds} beds x {len(shape.sensors)} sensors x {RATE_HZ} Hz, "
        f"router {endpoint} (own process), kill -9 every {a.interval_s:g} s after "
        f"{a.warmup_s:g} s; {seconds:g} s of data",
        flush=True,
    )
    router = Router(endpoint, root / "router.log")
    pipe = live = sender = None
    kills: list[dict] = []
    try:
        cap.wait_port(router_port, 30.0)
        extra = ("--no-console", "--standby") if a.standby else ("--no-console",)
        pipe = cap.Pipeline(clinic, data, endpoint, root / "run.log", extra)
        live = cap.Live(endpoint)
        services = ("ingest/0", "fusion/0", "kinematics/0", "recorder/0")
        if not live.wait(lambda h: all(s in h for s in services), 90.0):
            raise RuntimeError(f"services did not report: {sorted(live.health)}; see run.log")
        sender = cap.Sender(root / "wire.npz", udp, seconds, root / "sent.json")
        t_go = time.monotonic()
        sender.go()
        deadline = t_go + a.warmup_s
        while time.monotonic() < deadline and len(live.calibrations) < a.beds:
            time.sleep(0.1)
        print(f"calibrated: {len(live.calibrations)}/{a.beds} beds", flush=True)
        for i, target in enumerate(TARGETS):
            due = t_go + a.warmup_s + i * a.interval_s
            while time.monotonic() < due:
                time.sleep(0.05)
            pid = router.proc.pid if target == "router" else _pid_of(pipe, target)
            if pid is None:
                raise RuntimeError(f"no {target} process to kill")
            rec_before = live.health.get("recorder/0", (0, {}))[1]
            t_kill_ns, t_kill = time.time_ns(), time.monotonic()
            os.kill(pid, signal.SIGKILL)
            if target == "router":
                router.proc.wait(timeout=10)
                router.start()  # as systemd (Restart=always, RestartSec=0) would
                new_pid, t_up = router.proc.pid, time.monotonic()
                cap.wait_port(router_port, 30.0)
                t_health = None
            else:
                new_pid = None
                while new_pid is None and time.monotonic() - t_kill < 30:
                    new_pid = _pid_of(pipe, target, not_pid=pid)
                    time.sleep(0.01)
                t_up = time.monotonic()
                key = f"{target}/0"
                after = t_kill_ns
                ok = live.wait(lambda h, k=key, t=after: h.get(k, (0,))[0] > t, 30.0)
                t_health = time.monotonic() if ok else None
            kills.append(
                {
                    "target": target,
                    "pid": pid,
                    "new_pid": new_pid,
                    "t_kill_ns": t_kill_ns,
                    "process_s": t_up - t_kill,
                    "health_s": None if t_health is None else t_health - t_kill,
                    # What the recorder had not written yet (its last report before the kill).
                    "recorder_queue_before": rec_before.get("queue"),
                }
            )
            print(f"killed {target} (pid {pid}); new pid {new_pid}", flush=True)
        sent = sender.result(seconds + 60.0)
        # Drained: the recorder's queue empty in a report after the last datagram.
        t_sent = time.time_ns()
        live.wait(
            lambda h: (
                h.get("recorder/0", (0, {}))[0] > t_sent and h["recorder/0"][1].get("queue", 1) == 0
            ),
            30.0,
        )
        health = {k: v[1] for k, v in live.health.items()}
        stop_s = pipe.stop(90.0)
        joints_live = list(live.joints)
    finally:
        if sender is not None:
            sender.kill()
        if live is not None:
            live.close()
        if pipe is not None:
            pipe.stop(5.0)
        router.stop()

    arrivals = _live_arrivals(joints_live)
    np.savez(root / "live.npz", **{b: t for b, t in arrivals.items()})
    recorded, files = _read_files(data)
    beds = [cap.bed_id(b) for b in range(a.beds)]
    dt_s = 1.0 / RATE_HZ
    for i, k in enumerate(kills):
        t0 = k["t_kill_ns"]
        nxt = kills[i + 1]["t_kill_ns"] if i + 1 < len(kills) else t0 + 10_000_000_000
        prev = kills[i - 1]["t_kill_ns"] if i else t0 - 6_000_000_000
        # From halfway since the previous kill to the next one: a recorder that was behind
        # loses what it had queued, samples from well before its kill.
        lo, hi = max(t0 - 6_000_000_000, (prev + t0) // 2), min(nxt, t0 + 10_000_000_000)
        empty = np.zeros(0, np.int64)
        live_gaps = [_longest_gap(arrivals.get(b, empty), lo, hi) for b in beds]
        rec_gaps = [_longest_gap(recorded.get(b, empty), lo, hi) for b in beds]
        # Data flows again: the end of the longest gap, live (the recorder: in its files).
        gaps = rec_gaps if k["target"] == "recorder" else live_gaps
        k["flows_s"] = max(
            (max(end - t0, 0) * 1e-9 if g > 0.3 else 0.0 for g, end in gaps), default=0.0
        )
        k["live_hole_s"] = max(g for g, _ in live_gaps)
        k["recorded_hole_s"] = max(g for g, _ in rec_gaps)
        k["recorded_hole_median_s"] = float(np.median([g for g, _ in rec_gaps]))
        k["lost_s"] = max(k["recorded_hole_s"] - dt_s, 0.0)
        k["beds_losing_over_1s"] = sum(g - dt_s > 1.0 for g, _ in rec_gaps)
        k["recorded_hole_starts_s"] = min((end - t0) * 1e-9 - g for g, end in rec_gaps)
    out = {
        "benchmark": "faults",
        "argv": sys.argv[1:],
        "beds": a.beds,
        "shape": shape.name,
        "standby": a.standby,
        "seconds": seconds,
        "sent_records": sent["records"],
        "kills": kills,
        "files": files,
        "stop_s": stop_s,
        "ingest_lost": sum(s.get("lost", 0) for s in health.get("ingest/0", {}).get("sensors", [])),
        "recorder_health": {
            k: health.get("recorder/0", {}).get(k)
            for k in ("write_errors", "not_written", "queue_dropped", "recovered_files")
        },
        "root": str(root),
    }
    if not a.keep:
        shutil.rmtree(root, ignore_errors=True)
    return out


def print_table(r: dict) -> None:
    print(
        f"\n{r['beds']} beds ({r['shape']}), {r['seconds']:g} s, router a separate process, "
        f"run {'--standby' if r['standby'] else 'cold restarts'}\n"
        f"{'killed':<11} {'restarted by':<13} {'process s':>9} {'health s':>8} "
        f"{'flows s':>7} {'live hole s':>11} {'rec hole s':>10} {'median':>6} {'lost s':>6} "
        f"{'beds >1s':>8} {'rec queue':>9}"
    )
    for k in r["kills"]:
        by = "benchmark" if k["target"] == "router" else "run"
        hs = "-" if k["health_s"] is None else f"{k['health_s']:.2f}"
        print(
            f"{k['target']:<11} {by:<13} {k['process_s']:>9.2f} {hs:>8} {k['flows_s']:>7.2f} "
            f"{k['live_hole_s']:>11.2f} {k['recorded_hole_s']:>10.2f} "
            f"{k['recorded_hole_median_s']:>6.2f} {k['lost_s']:>6.2f} "
            f"{k['beds_losing_over_1s']:>8} {k['recorder_queue_before'] or 0:>9}"
        )
    f = r["files"]
    print(
        f"files: {f['files']} read by recording.reader, {f['unreadable']} unreadable, "
        f"{f['torn']} torn (no footer) at the end, {f['incomplete']} incomplete; "
        f"recorder health at the end: {r['recorder_health']}; stop {r['stop_s']:.1f} s"
    )


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--beds", type=int, default=50)
    p.add_argument("--shape", choices=["arm", "body"], default="arm")
    p.add_argument("--warmup-s", type=float, default=15.0, help="before the first kill (15)")
    p.add_argument("--interval-s", type=float, default=12.0, help="between kills (12)")
    p.add_argument("--tail-s", type=float, default=8.0, help="after the last kill (8)")
    p.add_argument("--standby", action="store_true", help="kinestream run --standby")
    p.add_argument("--keep", help="keep the clinic, logs and MCAP files under this directory")
    a = p.parse_args()
    r = run(a)
    print_table(r)
    print(json.dumps(r))
    with contextlib.suppress(Exception):
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
