"""The clinic console in a real browser (issue 13): Debian's chromium driven by Playwright against
a real `kinestream run` with two simulated patients and a real `kinestream console`.

Log in, see both beds move, calibrate one (the stillness check's result on the page), reassign
a sensor and change a patient pseudonym (an invalid edit first: the clinic file's error), stop
and start a session, open its report and exports; a bed whose sensors stop turns red.
Screenshots of each page at tablet size go to tests/artifacts/console/ (kept out of git).
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from schemas import bundles, keys
from schemas.messages import Analytics, from_bytes
from tests.conftest import ROOT, free_port, kinestream, stop, wait_for
from tests.integration.pipeline_support import Clinic, Tap

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]
CHROMIUM = Path("/usr/bin/chromium")
ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]  # fmt: skip
TABLET = {"width": 1024, "height": 768}
ARTIFACTS = ROOT / "tests" / "artifacts" / "console"
ADMIN, ADMIN_PASSWORD = "clinic-admin", "admin-pass-1234"


def _artifacts() -> Path:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    ignore = ARTIFACTS.parent / ".gitignore"
    if not ignore.exists():
        ignore.write_text("*\n")
    return ARTIFACTS


def _add_user(data: Path, name: str, password: str, role: str) -> None:
    res = subprocess.run(
        [sys.executable, "-m", "services.cli", "console", "--data", str(data),
         "--add-user", name, "--role", role],
        cwd=ROOT, env={**os.environ, "KINESTREAM_CONSOLE_PASSWORD": password},
        capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    assert res.returncode == 0, res.stdout + res.stderr


def _up(url: str) -> bool:
    try:
        with urllib.request.urlopen(url + "/login", timeout=1) as r:
            return r.status == 200
    except OSError:
        return False


# The WebGL canvas read back (preserveDrawingBuffer): how many pixels show sensor data (the
# segments' blues) in each cell of a 16 x 12 grid.
_PIXELS = """() => {
  const c = document.getElementById("limb"), gl = c.getContext("webgl");
  const w = c.width, h = c.height, px = new Uint8Array(w * h * 4);
  gl.readPixels(0, 0, w, h, gl.RGBA, gl.UNSIGNED_BYTE, px);
  const grid = new Array(16 * 12).fill(0);
  let blue = 0;
  for (let y = 0; y < h; y++) for (let x = 0; x < w; x++) {
    const i = 4 * (y * w + x), r = px[i], g = px[i + 1], b = px[i + 2];
    if (b > r + 40 && b > g + 20) {
      blue++;
      grid[Math.floor(y * 12 / h) * 16 + Math.floor(x * 16 / w)]++;
    }
  }
  return { w, h, blue, grid };
}"""


def _published(tap: Tap, bed: str, segment: str) -> np.ndarray:
    """Every orientation fusion published for one segment of a bed (w, x, y, z rows)."""
    out = [
        s.samples["quat"]
        for _, payload in tap.snapshot()
        for s in bundles.decode_streams(payload)
        if s.owner == bed and s.name == segment
    ]
    return np.concatenate(out) if out else np.empty((0, 4))


def _turn_deg(q1, q2) -> float:
    return float(np.degrees(2 * np.arccos(min(1.0, abs(float(np.dot(q1, q2)))))))


def check_3d_view(page, segments: Tap) -> None:
    """The bed page's WebGL avatar draws the segment orientations fusion publishes, chained at
    the joints, renders pixels that follow the arm, and turns when dragged."""
    page.wait_for_function(
        "() => window.limb3d && window.limb3d.drawn && window.limb3d.drawn.right_forearm"
    )
    assert page.evaluate("window.limb3d.mode") == "webgl"
    # One drawing: the orientations it used and where it put the joints.
    drawn, joints = page.evaluate("[window.limb3d.drawn, window.limb3d.joints]")
    assert {"right_upper_arm", "right_forearm"} <= set(drawn)

    def published(seg: str) -> bool:  # exactly one that fusion published (rounded to 1e-4)
        pub = _published(segments, "bed-1", seg)
        return bool(len(pub)) and float(np.min(np.max(np.abs(pub - drawn[seg]), axis=1))) < 2e-4

    for seg in ("right_upper_arm", "right_forearm"):
        assert wait_for(lambda s=seg: published(s), timeout=5), seg
    # The forearm hangs from the end of the upper arm, turned by its own quaternion.
    assert joints["right_forearm"][0] == joints["right_upper_arm"][1]
    w, x, y, z = drawn["right_forearm"]
    end = np.array(joints["right_forearm"][0]) + Rotation.from_quat([x, y, z, w]).apply(
        [0.0, -0.26, 0.0]
    )
    np.testing.assert_allclose(joints["right_forearm"][1], end, atol=2e-4)

    # It renders: the segments' blue, and the picture follows the arm as it moves.
    page.locator("#limb").scroll_into_view_if_needed()
    page.screenshot(path=str(_artifacts() / "bed-3d.png"))
    first = page.evaluate(_PIXELS)
    assert first["w"] >= 300 and first["h"] >= 300, first
    assert first["blue"] > 1500, first["blue"]
    q0 = page.evaluate("window.limb3d.drawn.right_forearm")
    page.wait_for_function(
        """(q0) => { const q = window.limb3d.drawn.right_forearm;
            const d = Math.abs(q[0]*q0[0] + q[1]*q0[1] + q[2]*q0[2] + q[3]*q0[3]);
            return 2 * Math.acos(Math.min(1, d)) > 0.5; }""",
        arg=q0,
        timeout=30_000,
    )
    q1 = page.evaluate("window.limb3d.drawn.right_forearm")
    moved = page.evaluate(_PIXELS)
    assert _turn_deg(q0, q1) > 28.0
    changed = sum(abs(a - b) for a, b in zip(first["grid"], moved["grid"], strict=True))
    assert changed > 150, (changed, first["grid"], moved["grid"])

    # Dragging 120 px turns the camera by one radian about the patient.
    yaw0 = page.evaluate("window.limb3d.view.yaw")
    box = page.locator("#limb").bounding_box()
    cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    page.mouse.move(cx, cy)
    page.mouse.down()
    page.mouse.move(cx + 120, cy, steps=6)
    page.mouse.up()
    assert page.evaluate("window.limb3d.view.yaw") == pytest.approx(yaw0 - 1.0, abs=1e-6)
    frames = page.evaluate("window.limb3d.frames")
    page.wait_for_function("(n) => window.limb3d.frames > n", arg=frames)


def _published_grades(tap: Tap, bed: str, joint: str) -> set[str]:
    """Kinematics' calibration quality figures for a bed's joint as the page writes them."""
    out = set()
    for _, payload in tap.snapshot():
        a = from_bytes(Analytics, payload)
        q = a.calibration_quality
        if a.bed == bed and a.joint == joint and q is not None:
            out.add(f"{q.grade} ±{q.uncertainty_deg:.2f}°")
    return out


def check_calibration_quality(page, analytics: Tap, where: str) -> str:
    """The grade and ± figure the page shows for bed-1's elbow (`where`: its element) is one
    kinematics published for it."""
    loc = page.locator(where)
    loc.wait_for(timeout=20_000)

    def shown_is_published() -> bool:
        text = loc.inner_text().strip()
        return text.startswith("Right elbow: ") and text.removeprefix("Right elbow: ") in (
            _published_grades(analytics, "bed-1", "right_elbow")
        )

    assert wait_for(shown_is_published, timeout=10), (
        loc.inner_text(), _published_grades(analytics, "bed-1", "right_elbow"),
    )  # fmt: skip
    return loc.inner_text()


# A poor grade on the bed page, drawn from the newest frame with bed-1's elbow made poor (the
# simulated patients calibrate well): red, the advice at the top; the next frame redraws it.
_POOR = """() => {
  frame = structuredClone(frame);
  const b = frame.beds.find((x) => x.id === "bed-1");
  b.calibration_quality = [{ joint: "right_elbow", label: "Right elbow", grade: "poor",
    uncertainty_deg: 3.46, functional: "none", notes: [],
    advice: "Recalibrate: the patient moved during the calibration pose (3.2°); hold it still." }];
  render();
  const top = document.getElementById("cal-poor");
  const q = document.querySelector("#cal-quality .quality");
  return { hidden: top.hidden, top: top.textContent, text: q.textContent,
           bg: getComputedStyle(q).backgroundColor, color: getComputedStyle(top).color };
}"""


def check_2d_fallback(pw, url: str) -> None:
    """A browser without WebGL gets the 2D drawing of the limb instead, from the same data."""
    ctx = pw.chromium.launch_persistent_context(
        tempfile.mkdtemp(prefix="console-chromium-nogl-"),
        executable_path=str(CHROMIUM), headless=True, viewport=TABLET,
        args=[*ARGS, "--disable-webgl", "--disable-3d-apis"],
    )  # fmt: skip
    try:
        page = ctx.new_page()
        page.goto(url + "/login")
        page.fill("#name", ADMIN)
        page.fill("#password", ADMIN_PASSWORD)
        page.click("button[type=submit]")
        page.wait_for_selector("a.bed")
        page.goto(url + "/#/bed/bed-1")
        page.wait_for_function("() => window.limb3d && window.limb3d.mode === '2d'")
        page.wait_for_function(
            """() => {
              const c = document.getElementById("limb");
              const d = c.getContext("2d").getImageData(0, 0, c.width, c.height).data;
              let blue = 0;
              for (let i = 0; i < d.length; i += 4)
                if (d[i + 2] > d[i] + 40 && d[i + 2] > d[i + 1] + 20) blue++;
              return blue > 300;
            }"""
        )
        page.screenshot(path=str(_artifacts() / "bed-2d-fallback.png"))
    finally:
        ctx.close()


_LAYOUT = """(sel) => {
  const px = (e, p) => parseFloat(getComputedStyle(e)[p]);
  const big = [...document.querySelectorAll(sel)];
  const buttons = [...document.querySelectorAll("main button:not(.small)")]
    .filter((b) => b.offsetParent);
  return { overflow: document.documentElement.scrollWidth - window.innerWidth, n: big.length,
           fontPx: Math.min(...big.map((e) => px(e, "fontSize"))),
           buttonPx: Math.min(...buttons.map((b) => b.getBoundingClientRect().height)) };
}"""


def check_tablet(page, big: str) -> None:
    """Landscape and portrait tablet: nothing wider than the screen, the live numbers large
    enough to read from the next bed (40 px and up), buttons a finger's size (44 px)."""
    for size in (TABLET, {"width": TABLET["height"], "height": TABLET["width"]}):
        page.set_viewport_size(size)
        page.wait_for_function("(w) => window.innerWidth === w", arg=size["width"])
        got = page.evaluate(_LAYOUT, big)
        assert got["overflow"] <= 0 and got["n"] >= 1, (size, got)
        assert got["fontPx"] >= 40 and got["buttonPx"] >= 44, (size, got)
    page.set_viewport_size(TABLET)


def _angle(page, bed: str) -> str:
    return page.inner_text(f'a.bed[data-bed="{bed}"] [data-column$="elbow_flexion_deg"] .value')


@pytest.fixture
def clinic_console(tmp_path, anchor, zsession):
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} not installed (Debian package chromium)")
    clinic = Clinic(tmp_path, site="console", units=2, seed=5)
    health = Tap(zsession, keys.health_any(clinic.site))
    clinic.start(anchor)
    procs: list[subprocess.Popen] = []
    try:
        clinic.wait_ready(health)
        _add_user(clinic.data, ADMIN, ADMIN_PASSWORD, "admin")
        port = free_port()
        console = kinestream(
            ["console", "--config", str(clinic.config), "--data", str(clinic.data),
             "--port", str(port), "--connect", anchor, "--log-level", "WARNING"],
        )  # fmt: skip
        procs.append(console)
        url = f"http://127.0.0.1:{port}"
        assert wait_for(lambda: _up(url) or console.poll() is not None, timeout=30)
        assert console.poll() is None, console.communicate()[0]
        # Still for 20 s (calibration pose: time to log in and calibrate), then the protocol.
        segments = Tap(zsession, keys.data_any(clinic.site, "segment"))
        analytics = Tap(zsession, keys.bed_leaf_any(clinic.site, "analytics"))
        sim = kinestream(clinic.sim_args("--duration", "140", "--static-s", "20"))
        procs.append(sim)
        yield clinic, url, sim, anchor, segments, analytics
    finally:
        for name, p in zip(("console", "simulator"), procs, strict=False):
            text = stop(p, timeout=20) if p.poll() is None else p.communicate()[0]
            print(f"--- {name} ---\n{text}")
        out = stop(clinic.run, timeout=60) if clinic.run else ""
        print(f"--- kinestream run ---\n{out}")  # shown when the test fails
        assert clinic.run.returncode == 0, out


def test_console_in_a_real_browser(clinic_console) -> None:
    from playwright.sync_api import expect, sync_playwright

    clinic, url, sim, anchor, segments, analytics = clinic_console
    shots = _artifacts()
    with sync_playwright() as pw:
        ctx = pw.chromium.launch_persistent_context(
            tempfile.mkdtemp(prefix="console-chromium-"),
            executable_path=str(CHROMIUM), headless=True, args=ARGS, viewport=TABLET,
        )  # fmt: skip
        try:
            errors: list[str] = []
            page = ctx.new_page()
            page.on("pageerror", lambda e: errors.append(str(e)))
            expect.set_options(timeout=20_000)

            # Log in: a wrong password is refused, the right one opens the overview.
            page.goto(url + "/")
            page.fill("#name", ADMIN)
            page.fill("#password", "wrong-password")
            page.click("button[type=submit]")
            expect(page.locator("#error")).to_have_text("wrong user name or password")
            page.fill("#password", ADMIN_PASSWORD)
            page.click("button[type=submit]")
            expect(page.locator("#who")).to_have_text(f"{ADMIN} (clinic admin)")
            expect(page.locator("a.bed")).to_have_count(2)
            expect(page.locator('a.bed[data-bed="bed-1"] .name')).to_have_text("Bed 1")
            expect(page.locator('a.bed[data-bed="bed-2"] .patient')).to_have_text(
                "patient " + clinic.clinic.bed("bed-2").patient
            )

            # Calibrate bed-1 while the patient holds the calibration pose, once its sensors are
            # heard (the simulator computes its whole session before it sends).
            expect(page.locator('a.bed[data-bed="bed-1"]')).to_have_class(
                re.compile(r"\bok\b"), timeout=30_000
            )
            page.click('a.bed[data-bed="bed-1"]')
            expect(page.locator("#calibrate")).to_be_enabled()
            page.click("#calibrate")
            expect(page.locator("#cal-ok")).to_contain_text(
                "Stillness check passed", timeout=30_000
            )
            expect(page.locator("#cal-ok li")).to_have_count(2)
            expect(page.locator("#cal-ok")).to_contain_text("right upper arm: mount corrected by")
            # Kinematics' calibration quality figure of the elbow, beside the calibration state.
            check_calibration_quality(
                page, analytics, '#cal-quality [data-joint="right_elbow"] .quality'
            )
            poor = page.evaluate(_POOR)
            assert not poor["hidden"] and poor["text"] == "Right elbow: poor ±3.46°", poor
            assert poor["top"] == (
                "Right elbow: calibration poor (±3.46°). Recalibrate: the patient moved during "
                "the calibration pose (3.2°); hold it still."
            )
            assert poor["bg"] == "rgb(198, 40, 40)" and poor["color"] == "rgb(198, 40, 40)", poor
            page.screenshot(path=str(shots / "bed-calibrated.png"))

            # Both beds move: their elbow flexion rises well above the calibration pose.
            page.click("#nav-overview")
            for bed in ("bed-1", "bed-2"):
                first = _angle(page, bed)
                page.wait_for_function(
                    """([bed, first]) => {
                        const v = document.querySelector(
                          `a.bed[data-bed="${bed}"] [data-column$="elbow_flexion_deg"] .value`);
                        return v && v.textContent !== first && parseFloat(
                          v.textContent.replace("−", "-")) > 45;
                    }""",
                    arg=[bed, first],
                    timeout=40_000,
                )
            expect(page.locator('a.bed[data-bed="bed-1"]')).to_have_class(re.compile(r"\bok\b"))
            expect(page.locator('a.bed[data-bed="bed-2"] .sensors div')).to_have_count(2)
            expect(page.locator('a.bed[data-bed="bed-2"] .sensors')).to_contain_text("Left forearm")
            # Battery from the units' S records, per sensor (the simulator's: 60-100 %).
            batteries = page.locator('a.bed[data-bed="bed-2"] .sensors div')
            for k in range(2):
                expect(batteries.nth(k)).to_contain_text(re.compile(r"battery (6\d|[7-9]\d|100)%"))
            check_calibration_quality(
                page, analytics, 'a.bed[data-bed="bed-1"] .quality[data-joint="right_elbow"]'
            )
            page.screenshot(path=str(shots / "overview.png"))
            check_tablet(page, "a.bed .angle .value")

            # The bed page's 3D view while the patient exercises.
            page.click('a.bed[data-bed="bed-1"]')
            check_3d_view(page, segments)
            check_tablet(page, "#big .big")
            check_2d_fallback(pw, url)
            # Fusion calibrated bed-2 by itself in the calibration pose (nobody asked).
            page.goto(url + "/#/bed/bed-2")
            expect(page.locator("#cal-state")).to_contain_text("calibrated, automatic")
            expect(page.locator("#calibrating")).to_be_hidden()

            # Reassign a sensor: an invalid edit gets the clinic file's error, a valid one the
            # fusion's acknowledgement, and fusion then runs with it.
            page.click("#nav-assignment")
            row = page.locator('tr[data-bed="bed-2"][data-row="1"]')
            row.locator('[data-field="segment"]').select_option("left_upper_arm")
            page.click("#apply")
            expect(page.locator("#assign-msg")).to_contain_text(
                "beds[1]: Value error, segment 'left_upper_arm' assigned twice"
            )
            row.locator('[data-field="segment"]').select_option("left_forearm")
            row.locator('[data-field="mount"]').select_option(label="Aligned with the segment")
            page.click("#apply")
            expect(page.locator("#assign-msg")).to_contain_text("Assignment in force")
            expect(page.locator("#units tr[data-unit]")).to_have_count(2)
            page.locator("#assign-msg").scroll_into_view_if_needed()
            page.screenshot(path=str(shots / "assignment.png"))
            res = subprocess.run(
                [sys.executable, "-m", "services.cli", "assign", "--site", clinic.site,
                 "--json", "--connect", anchor],
                cwd=ROOT, capture_output=True, text=True, timeout=60, check=False,
            )  # fmt: skip
            assert res.returncode == 0, res.stdout + res.stderr
            reply = json.loads(res.stdout[res.stdout.index("{") :])
            forearm = next(
                s for b in reply["config"]["beds"] if b["id"] == "bed-2" for s in b["sensors"]
                if s["segment"] == "left_forearm"
            )  # fmt: skip
            assert forearm["mount_deg"] == [0.0, 0.0, 0.0]

            # The patient pseudonym of bed-2: a name is refused as in the clinic file.
            page.goto(url + "/#/bed/bed-2")
            expect(page.locator("#patient")).to_have_value(clinic.clinic.bed("bed-2").patient)
            # Its new mount dropped its calibration: fusion looks for the pose again.
            expect(page.locator("#cal-state")).to_contain_text("not calibrated now")
            expect(page.locator("#calibrating")).to_contain_text("automatic: waiting")
            page.fill("#patient", "Jane Doe")
            page.click("#save-patient")
            expect(page.locator("#patient-msg")).to_contain_text(
                "beds[1].patient: String should match pattern"
            )
            page.fill("#patient", "p-201")
            page.click("#save-patient")
            expect(page.locator("#patient-msg")).to_have_text("saved")

            # Stop bed-1's session, start a new one, stop it; then open its report.
            page.goto(url + "/#/bed/bed-1")
            state = page.locator("h1 + .state")
            expect(state).to_contain_text("recording")
            page.click("#stop")
            expect(state).to_have_text("idle")
            page.click("#start")
            expect(state).to_contain_text("recording · ")
            session = state.get_attribute("data-session")
            assert re.fullmatch(r"\d{8}T\d{6}Z-[0-9a-f]{6}", session), session
            since = len(segments.snapshot())
            # A new session: fusion drops the calibration and calibrates again by itself once
            # the patient holds the pose; meanwhile (exercising) the bed is "calibrating".
            cal = page.locator("#calibrating")
            expect(cal).to_be_visible()
            expect(cal).to_contain_text("automatic: waiting for the patient to hold still")
            assert cal.get_attribute("data-trigger") == "auto"
            expect(page.locator("#cal-state")).to_contain_text("not calibrated now")
            page.screenshot(path=str(shots / "bed-recording.png"))
            page.click("#nav-overview")
            expect(page.locator('a.bed[data-bed="bed-1"] .state')).to_have_text(
                "calibrating · recording"
            )
            expect(page.locator('a.bed[data-bed="bed-1"] .calfact')).to_contain_text(
                "calibration: automatic: waiting for the patient"
            )
            page.goto(url + "/#/bed/bed-1")
            expect(state).to_have_attribute("data-session", session)
            expect(state).to_contain_text(re.compile(r"recording · since \d\d:\d\d:\d\d"))

            # A few seconds of exercise in the new session: 3 s of bed-1's segment samples
            # published since it started.
            def exercised_s() -> float:
                t = [
                    s.samples["t_ns"]
                    for _, payload in segments.snapshot()[since:]
                    for s in bundles.decode_streams(payload)
                    if s.owner == "bed-1"
                ]
                t_ns = np.concatenate(t) if t else np.empty(0, np.int64)
                return (int(t_ns.max()) - int(t_ns.min())) / 1e9 if len(t_ns) else 0.0

            assert wait_for(lambda: exercised_s() >= 3.0, 30, 0.2), exercised_s()
            page.click("#stop")
            expect(state).to_have_text("idle")
            page.click("text=Recorded sessions")
            row = page.locator(f'#sessions tr[data-session="{session}"]')
            expect(row).to_have_count(1)
            page.screenshot(path=str(shots / "sessions.png"))
            with ctx.expect_page(timeout=120_000) as new:
                row.locator('[data-link="report"]').click()
            report = new.value
            report.wait_for_load_state()
            assert session in report.content()
            report.screenshot(path=str(shots / "report.png"), full_page=True)
            png = ctx.request.get(f"{url}/files/bed-1/{session}/report.png")
            assert png.ok and png.body()[:8] == b"\x89PNG\r\n\x1a\n"
            csv = ctx.request.get(f"{url}/files/bed-1/{session}/export.csv")
            assert csv.ok and csv.text().startswith("t_s,right_elbow_flexion_deg")
            mot = ctx.request.get(f"{url}/files/bed-1/{session}/export.mot")
            assert mot.ok and "right_elbow_flexion_deg" in mot.text()
            mcap = ctx.request.get(f"{url}/files/bed-1/{session}/recording.mcap")
            assert mcap.ok and mcap.body()[:8] == b"\x89MCAP0\r\n"
            report.close()

            # The sensors stop: the beds turn red.
            page.click("#nav-overview")
            expect(page.locator('a.bed[data-bed="bed-2"] .patient')).to_have_text("patient p-201")
            expect(page.locator('a.bed[data-bed="bed-2"]')).to_have_class(re.compile(r"\bok\b"))
            # When the card first turns red: how old the bed's newest sample is (its session
            # time against the console's clock at that frame: one host clock) and why.
            page.evaluate(
                """() => {
                  const card = document.querySelector('a.bed[data-bed="bed-2"]');
                  window.firstRed = null;
                  new MutationObserver(() => {
                    if (window.firstRed || !card.classList.contains("alarm")) return;
                    const b = frame.beds.find((x) => x.id === "bed-2");
                    window.firstRed = { ageMs: frame.t_ms - b.data_t_ms,
                      why: card.querySelector(".problem").textContent };
                  }).observe(card, { attributes: true, attributeFilter: ["class"] });
                }"""
            )
            sim.terminate()
            t0 = time.monotonic()
            expect(page.locator('a.bed[data-bed="bed-2"]')).to_have_class(
                re.compile(r"\balarm\b"), timeout=5_000
            )
            red_after_s = time.monotonic() - t0
            first_red = page.evaluate("window.firstRed")
            assert re.search(
                r"Left (upper arm|forearm): (losing data|no data for)", first_red["why"]
            )
            assert 0 < first_red["ageMs"] < 1000, first_red  # red within a second of the data
            expect(page.locator('a.bed[data-bed="bed-2"] .problem')).to_contain_text("no data for")
            page.screenshot(path=str(shots / "overview-stale.png"))
            print(f"bed red {red_after_s:.2f} s after its simulator was stopped, {first_red}")
            assert errors == []
        finally:
            ctx.close()
