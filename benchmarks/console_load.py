"""The clinic console under a clinic's load (issue 13: 30 beds at 60 Hz, the page within 200 ms).

A real `kinestream console` and a headless chromium on its overview page (all beds drawn); this
script stands in for fusion and kinematics and publishes, every `--pass-ms`, one segment bundle
and one joint bundle holding every bed's new samples (60 Hz per sensor, two segments and one
elbow per bed), stamped with the host clock. The page records, per frame and bed, how old the
newest sample is when the frame arrives (`window.consoleStats.lagMs`, same clock) and how long
drawing the frame took. First the baseline (2 beds fed), then the clinic (`--beds` fed), in the
same run with the same console and page. With `--bed-page`, then bed-1's page with the clinic
fed: its 3D view (WebGL) against the same page in a browser without WebGL (the 2D drawing).

    .venv/bin/python benchmarks/console_load.py [--beds 30] [--seconds 20] [--rate 15] [--bed-page]

With `--cpu` (no browser): the console's CPU per live sample at the capacity benchmark's arm
shape (`--beds` x 2 segments x `--hz`, a segment and a joint bundle of every bed every
`--pass-ms`, pre-encoded so the sender costs little), read from the console process's own CPU
time (/proc) over `--seconds`, with no page open and with `--watchers` websocket clients on the
overview (every bed, the heaviest page; `--view bed-1`: that bed's page), for each of
`--trees` (e.g. the tree before a change, `git archive` into a folder) alternating over
`--rounds`, and each as a ratio to the first tree in the same run:

    .venv/bin/python benchmarks/console_load.py --cpu --beds 250 --seconds 10 \
        --trees /tmp/old,. --rounds 2
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._local import ROOT, free_port
from runtime.transport import ZenohSettings, open_session
from schemas import batches, bundles, keys

SITE = "load"
ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]  # fmt: skip


def clinic_toml(beds: int) -> str:
    out = [f'site = "{SITE}"', "auto_calibrate = false"]
    for b in range(beds):
        out += ["[[beds]]", f'id = "bed-{b + 1}"', f'patient = "p-{b + 1:03d}"']
        for k, seg in enumerate(("right_upper_arm", "right_forearm")):
            out += ["[[beds.sensors]]", f'unit = "u{b:02d}"', f"sensor = {k}", f'segment = "{seg}"']
    return "\n".join(out) + "\n"


def publisher(session, *, beds: list[int], pass_s: float, stop: threading.Event) -> None:
    """Bundles as fusion and kinematics send them: all beds' new samples, once per pass."""
    seg_key, joint_key = keys.data(SITE, "segment", "0"), keys.data(SITE, "joint", "0")
    owed = 0.0
    t_last = time.monotonic()
    while not stop.is_set():
        now = time.monotonic()
        owed += (now - t_last) * 60.0
        t_last = now
        n, owed = int(owed), owed - int(owed)
        if n:
            t_ns = time.time_ns() - (np.arange(n)[::-1] * 16_666_667)
            seg, joint = bundles.BundleWriter(), bundles.BundleWriter()
            for b in beds:
                phase = 2 * math.pi * 0.3 * (t_ns * 1e-9) + b
                for name, amp in (("right_upper_arm", 0.3), ("right_forearm", 1.0)):
                    s = batches.SEGMENT.empty(n)
                    half = 0.5 * amp * (1.0 + np.sin(phase))  # about the segment's Z: flexion
                    s["t_ns"], s["flags"] = t_ns, 0
                    s["quat"] = np.stack([np.cos(half), 0 * half, 0 * half, np.sin(half)], axis=1)
                    seg.add(batches.SEGMENT, f"bed-{b + 1}", name, s)
                j = batches.JOINT.empty(n)
                j["t_ns"] = t_ns
                j["angles"][:, 0] = np.radians(60 + 55 * np.sin(phase))
                j["angles"][:, 1] = np.radians(30 * np.cos(phase))
                j["angles"][:, 2] = np.nan
                joint.add(batches.JOINT, f"bed-{b + 1}", "right_elbow", j)
            session.put(seg_key, seg.finish())
            session.put(joint_key, joint.finish())
        stop.wait(max(0.0, pass_s - (time.monotonic() - now)))


# --- --cpu: the console process's CPU per sample ------------------------------------------------
def cpu_bundles(beds: int, n: int) -> tuple[bytes, bytes]:
    """One pass's segment and joint bundles with `n` samples per stream (arm shape)."""
    t_ns = time.time_ns() + np.arange(n) * 8_333_333
    seg, joint = bundles.BundleWriter(), bundles.BundleWriter()
    for b in range(beds):
        for name in ("right_upper_arm", "right_forearm"):
            s = batches.SEGMENT.empty(n)
            s["t_ns"], s["flags"], s["quat"] = t_ns, batches.FLAG_CALIBRATED, [1.0, 0, 0, 0]
            seg.add(batches.SEGMENT, f"bed-{b + 1}", name, s)
        j = batches.JOINT.empty(n)
        j["t_ns"], j["angles"] = t_ns, [0.5 + 0.01 * b, 0.1, np.nan]
        joint.add(batches.JOINT, f"bed-{b + 1}", "right_elbow", j)
    return seg.finish(), joint.finish()


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def watcher(url: str, cookie: str, view: str, stop: threading.Event, frames: list[int]) -> None:
    """A page (the overview, or a bed's page: `view` is its bed): reads every frame sent."""
    from websockets.sync.client import connect

    ws_url = url.replace("http://", "ws://") + "/ws"
    with connect(ws_url, additional_headers={"Cookie": cookie}, max_size=None) as ws:
        ws.send(json.dumps({"view": "all"} if view == "all" else {"view": "bed", "bed": view}))
        while not stop.is_set():
            try:
                ws.recv(timeout=0.5)
            except TimeoutError:
                continue
            frames[0] += 1


def login_cookie(url: str) -> str:
    req = urllib.request.Request(
        url + "/api/login", data=json.dumps({"name": "load", "password": "load-pass-123"}).encode(),
        headers={"Content-Type": "application/json"}, method="POST",
    )  # fmt: skip
    with urllib.request.urlopen(req, timeout=10) as r:
        return r.headers["Set-Cookie"].split(";", 1)[0]


def start_console(
    tree: Path, args, anchor: str, *, prefix: str, pythonpath: bool
) -> tuple[subprocess.Popen, str]:
    """A console of `tree` (its clinic of `args.beds` beds, a fresh data folder, the admin
    `load`) connected to `anchor`, `tree` on PYTHONPATH if `pythonpath`: (process, url)."""
    tmp = Path(tempfile.mkdtemp(prefix=prefix))
    (tmp / "clinic.toml").write_text(clinic_toml(args.beds))
    env = {**os.environ, "KINESTREAM_CONSOLE_PASSWORD": "load-pass-123"}
    if pythonpath:
        env["PYTHONPATH"] = str(tree)
    run = [sys.executable, "-m", "services.cli", "console", "--data", str(tmp / "data")]
    subprocess.run([*run, "--add-user", "load", "--role", "admin"], env=env, check=True,
                   cwd=tree, capture_output=True)  # fmt: skip
    port = free_port()
    console = subprocess.Popen(
        [*run, "--config", str(tmp / "clinic.toml"), "--port", str(port), "--connect", anchor,
         "--rate", str(args.rate), "--log-level", "WARNING"],
        cwd=tree, env=env,
    )  # fmt: skip
    return console, f"http://127.0.0.1:{port}"


def wait_up(url: str, *, timeout_s: float = 30.0) -> None:
    """Until the console answers (or `timeout_s`: the next request then says why)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            urllib.request.urlopen(url + "/login", timeout=1).close()
            break
        except OSError:
            time.sleep(0.2)


def cpu_step(tree: Path, args, session, anchor: str, *, watchers: int) -> dict:
    """One fresh console of `tree` fed for `args.seconds`: its CPU per segment sample."""
    console, url = start_console(tree, args, anchor, prefix="console-cpu-", pythonpath=True)
    stop = threading.Event()
    frames = [0]
    threads = []
    pass_s = args.pass_ms / 1000
    per_pass = args.hz * pass_s  # samples per stream per pass (2.4 at 120 Hz, 20 ms)
    pool = {n: cpu_bundles(args.beds, n) for n in (int(per_pass), int(per_pass) + 1)}
    seg_key, joint_key = keys.data(SITE, "segment", "0"), keys.data(SITE, "joint", "0")
    try:
        wait_up(url)
        cookie = login_cookie(url)
        for _ in range(watchers):
            th = threading.Thread(
                target=watcher, args=(url, cookie, args.view, stop, frames), daemon=True
            )
            th.start()
            threads.append(th)
        sent = owed = 0.0
        t_start = time.monotonic()
        c0 = None
        nxt = t_start
        while True:
            now = time.monotonic()
            if c0 is None and now - t_start >= 2.0:  # warmed up: the count starts
                c0, t0, sent, f0 = cpu_s(console.pid), now, 0.0, frames[0]
            if c0 is not None and now - t0 >= args.seconds:
                break
            owed += per_pass
            n = int(owed)
            owed -= n
            seg, joint = pool[n]
            session.put(seg_key, seg)
            session.put(joint_key, joint)
            sent += n * 2 * args.beds  # segment samples: the raw samples they come from
            nxt += pass_s
            time.sleep(max(0.0, nxt - time.monotonic()))
        cpu = cpu_s(console.pid) - c0
        wall = time.monotonic() - t0
        got = frames[0] - f0
    finally:
        stop.set()
        for th in threads:
            th.join(timeout=5)
        console.terminate()
        console.wait(timeout=20)
    return {
        "tree": str(tree), "watchers": watchers, "view": args.view if watchers else None,
        "beds": args.beds,
        "samples_per_s": round(sent / wall), "console_cpu_pct": round(100 * cpu / wall, 2),
        "us_per_sample": round(1e6 * cpu / sent, 3), "frames_per_s": round(got / wall, 1),
    }  # fmt: skip


def cpu_main(args) -> int:
    trees = [Path(t).resolve() for t in args.trees.split(",")]
    anchor = f"tcp/127.0.0.1:{free_port()}"
    host = open_session(ZenohSettings(listen=[anchor], connect=[]))
    session = open_session(ZenohSettings(connect=[anchor]))
    rows = []
    try:
        for _ in range(args.rounds):
            for w in (0, args.watchers):
                for tree in trees:  # alternating, so the host's load falls on each alike
                    row = cpu_step(tree, args, session, anchor, watchers=w)
                    print(json.dumps(row), flush=True)
                    rows.append(row)
    finally:
        session.close()
        host.close()
    for w in (0, args.watchers):
        base = [
            r["us_per_sample"] for r in rows if r["watchers"] == w and r["tree"] == str(trees[0])
        ]
        for tree in trees:
            got = [
                r["us_per_sample"] for r in rows if r["watchers"] == w and r["tree"] == str(tree)
            ]
            ratio = sum(got) / max(sum(base), 1e-9)
            print(f"{w} watching, {tree}: {', '.join(f'{g:.3f}' for g in got)} µs CPU per sample "
                  f"(x{ratio:.3f} of {trees[0].name or trees[0]})")  # fmt: skip
    return 0


def measure(page, session, *, beds: list[int], seconds: float, pass_s: float) -> dict:
    stop = threading.Event()
    th = threading.Thread(
        target=publisher, args=(session,), kwargs={"beds": beds, "pass_s": pass_s, "stop": stop}
    )
    th.start()
    time.sleep(2.0)  # warm up: every card built
    page.evaluate("Object.assign(window.consoleStats, "
                  "{lagMs: [], serverLagMs: [], renderMs: [], frames: 0})")  # fmt: skip
    time.sleep(seconds)
    stats = page.evaluate("window.consoleStats")
    stop.set()
    th.join()
    lag, render = np.array(stats["lagMs"]), np.array(stats["renderMs"])
    server = np.array(stats["serverLagMs"])
    return {
        "beds": len(beds),
        "frames_per_s": round(stats["frames"] / seconds, 1),
        "lag_ms_p50": float(np.percentile(lag, 50)),
        "lag_ms_p95": float(np.percentile(lag, 95)),
        "lag_ms_max": float(lag.max()),
        "of_which_console_ms_p95": float(np.percentile(server, 95)),
        "render_ms_p95": round(float(np.percentile(render, 95)), 1),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--beds", type=int, default=30)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--rate", type=float, default=15.0, help="console frames per second")
    ap.add_argument("--pass-ms", type=float, default=50.0, help="publish period, ms")
    ap.add_argument("--bed-page", action="store_true", help="also bed-1's page: 3D against 2D")
    ap.add_argument("--cpu", action="store_true", help="the console's CPU per sample, no browser")
    ap.add_argument("--hz", type=float, default=120.0, help="--cpu: samples/s per sensor")
    ap.add_argument("--watchers", type=int, default=1, help="--cpu: pages open")
    ap.add_argument("--view", default="all", help="--cpu: what they show: all, or a bed id")
    ap.add_argument("--trees", default=str(ROOT), help="--cpu: source trees, comma-separated")
    ap.add_argument("--rounds", type=int, default=1, help="--cpu: alternations of the trees")
    args = ap.parse_args()
    if args.cpu:
        if args.pass_ms == 50.0:
            args.pass_ms = 20.0  # fusion's pass at clinic scale: ~2.4 samples per stream
        return cpu_main(args)
    from playwright.sync_api import sync_playwright

    anchor = f"tcp/127.0.0.1:{free_port()}"
    host = open_session(ZenohSettings(listen=[anchor], connect=[]))
    session = open_session(ZenohSettings(connect=[anchor]))
    console, url = start_console(ROOT, args, anchor, prefix="console-load-", pythonpath=False)
    try:
        wait_up(url)
        with sync_playwright() as pw:

            def browser(*extra: str):
                ctx = pw.chromium.launch_persistent_context(
                    tempfile.mkdtemp(prefix="console-load-chromium-"),
                    executable_path="/usr/bin/chromium", headless=True, args=[*ARGS, *extra],
                    viewport={"width": 1280, "height": 800},
                )  # fmt: skip
                page = ctx.new_page()
                page.goto(url + "/login")
                page.fill("#name", "load")
                page.fill("#password", "load-pass-123")
                page.click("button[type=submit]")
                page.wait_for_selector("a.bed")
                return ctx, page

            ctx, page = browser()
            pass_s = args.pass_ms / 1000
            every = list(range(args.beds))
            rows = [
                measure(page, session, beds=[0, 1], seconds=args.seconds, pass_s=pass_s),
                measure(page, session, beds=every, seconds=args.seconds, pass_s=pass_s),
            ]
            ctx.close()
            if args.bed_page:
                for view, extra in (
                    ("webgl", ()),
                    ("2d", ("--disable-webgl", "--disable-3d-apis")),
                ):
                    ctx, page = browser(*extra)
                    page.goto(url + "/#/bed/bed-1")
                    page.wait_for_function(
                        "(m) => window.limb3d && window.limb3d.mode === m", arg=view
                    )
                    row = measure(page, session, beds=every, seconds=args.seconds, pass_s=pass_s)
                    rows.append({"page": f"bed-1, {view}", **row})
                    ctx.close()
    finally:
        console.terminate()
        console.wait(timeout=20)
        session.close()
        host.close()
    base, load = rows[:2]
    for r in rows:
        print(json.dumps(r))
    print(
        f"{load['beds']} beds vs {base['beds']}: lag p95 {load['lag_ms_p95']:.0f} ms vs "
        f"{base['lag_ms_p95']:.0f} ms (x{load['lag_ms_p95'] / max(base['lag_ms_p95'], 1):.2f}), "
        f"frames {load['frames_per_s']}/s vs {base['frames_per_s']}/s"
    )
    if len(rows) == 4:
        d3, d2 = rows[2:]
        ratio = d3["render_ms_p95"] / max(d2["render_ms_p95"], 0.1)
        print(
            f"bed page with {load['beds']} beds fed: drawing p95 {d3['render_ms_p95']} ms in 3D vs "
            f"{d2['render_ms_p95']} ms in 2D (x{ratio:.1f}), "
            f"lag p95 {d3['lag_ms_p95']:.0f} vs {d2['lag_ms_p95']:.0f} ms"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
