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

import pytest

from schemas import keys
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
        sim = kinestream(clinic.sim_args("--duration", "75", "--static-s", "20"))
        procs.append(sim)
        yield clinic, url, sim, anchor
    finally:
        for name, p in zip(("console", "simulator"), procs, strict=False):
            text = stop(p, timeout=20) if p.poll() is None else p.communicate()[0]
            print(f"--- {name} ---\n{text}")
        out = stop(clinic.run, timeout=60) if clinic.run else ""
        print(f"--- kinestream run ---\n{out}")  # shown when the test fails
        assert clinic.run.returncode == 0, out


def test_console_in_a_real_browser(clinic_console) -> None:
    from playwright.sync_api import expect, sync_playwright

    clinic, url, sim, anchor = clinic_console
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
            expect(page.locator('a.bed[data-bed="bed-2"] .sensors')).to_contain_text("battery")
            page.screenshot(path=str(shots / "overview.png"))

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
            page.screenshot(path=str(shots / "bed-recording.png"))
            time.sleep(3.0)  # a few seconds of exercise in the new session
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
            sim.terminate()
            t0 = time.monotonic()
            expect(page.locator('a.bed[data-bed="bed-2"]')).to_have_class(
                re.compile(r"\balarm\b"), timeout=5_000
            )
            red_after_s = time.monotonic() - t0
            expect(page.locator('a.bed[data-bed="bed-2"] .problem')).to_contain_text("no data for")
            page.screenshot(path=str(shots / "overview-stale.png"))
            print(f"bed red {red_after_s:.2f} s after its simulator was stopped")
            assert errors == []
        finally:
            ctx.close()
