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
    args = ap.parse_args()
    from playwright.sync_api import sync_playwright

    tmp = Path(tempfile.mkdtemp(prefix="console-load-"))
    (tmp / "clinic.toml").write_text(clinic_toml(args.beds))
    anchor = f"tcp/127.0.0.1:{free_port()}"
    host = open_session(ZenohSettings(listen=[anchor], connect=[]))
    session = open_session(ZenohSettings(connect=[anchor]))
    env = {**os.environ, "KINESTREAM_CONSOLE_PASSWORD": "load-pass-123"}
    run = [sys.executable, "-m", "services.cli", "console", "--data", str(tmp / "data")]
    subprocess.run([*run, "--add-user", "load", "--role", "admin"], env=env, check=True,
                   cwd=ROOT, capture_output=True)  # fmt: skip
    port = free_port()
    console = subprocess.Popen(
        [*run, "--config", str(tmp / "clinic.toml"), "--port", str(port), "--connect", anchor,
         "--rate", str(args.rate), "--log-level", "WARNING"],
        cwd=ROOT, env=env,
    )  # fmt: skip
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            try:
                urllib.request.urlopen(url + "/login", timeout=1).close()
                break
            except OSError:
                time.sleep(0.2)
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
