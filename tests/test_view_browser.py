"""The live view in a real browser: headless Chromium (Debian's package) driven by Playwright,
against `pneuservo run` on the simulated rig and `pneuservo view`, both real subprocesses.

The screenshot goes to $PNEUSERVO_ARTIFACTS (default: pytest's temporary directory); its
path is printed."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Callable, Iterator

import pytest
from playwright.sync_api import Page, sync_playwright

from conftest import PNEUSERVO, REPO, finish, last_json
from hal.config import RigConfig
from pneuservo.cli.ctl import Client
from pneuservo.errors import CommandError

CHROMIUM = "/usr/bin/chromium"
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"]
CALM = ["--set", "safety.overrun_max=1000"]  # a shared CI machine stalls for ms (see test_daemon_run)
SAFE_VALVE = 0.0 if RigConfig().valve.safe == "B" else 1.0


def wait(pred: Callable[[], object], timeout: float = 15.0, what: str = "condition") -> object:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


class Rig:
    """The daemon and the view, as subprocesses; status() asks the daemon directly, not the page."""

    def __init__(self, d: Path) -> None:
        self.dir = d
        self.sock = d / "s.sock"
        self.daemon = subprocess.Popen(PNEUSERVO + ["run", "--socket", str(self.sock), *CALM], cwd=REPO,
                                       stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        wait(lambda: self.status(), 30, "the daemon")
        self.view = subprocess.Popen(PNEUSERVO + ["view", "--socket", str(self.sock), "--port", "0"], cwd=REPO,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        line = self.view.stdout.readline()
        assert line.startswith("{"), self.view.communicate()[1][-2000:]
        info = json.loads(line)
        self.url = info["url"]
        self.token = Path(info["token_file"]).read_text().strip()
        assert self.url.startswith("http://127.0.0.1:")  # loopback by default

    def status(self) -> dict:
        assert self.daemon.poll() is None, self.daemon.communicate()[1][-2000:]
        try:
            c = Client(self.sock, 2.0)
        except CommandError:
            return {}
        try:
            reply, _ = c.request("status")
        finally:
            c.close()
        return reply.get("result") or {} if reply.get("ok") else {}

    def stop(self) -> dict:
        self.view.send_signal(signal.SIGTERM)
        rc, _, err = finish(self.view, 20)
        assert rc == 0, err[-2000:]
        self.daemon.send_signal(signal.SIGTERM)
        rc, out, err = finish(self.daemon, 30)
        assert rc == 0, err[-2000:]
        return last_json(out)


@pytest.fixture(scope="module")
def rig() -> Iterator[Rig]:
    d = Path(tempfile.mkdtemp(prefix="psbrowse-", dir="/tmp"))
    r = None
    try:
        r = Rig(d)
        yield r
        summary = r.stop()
        assert summary["dsp"]["state"] == "SAFE"
    finally:
        for p in (getattr(r, "view", None), getattr(r, "daemon", None)):
            if p is not None and p.poll() is None:
                p.kill()
                p.communicate()
        shutil.rmtree(d, ignore_errors=True)


@pytest.fixture(scope="module")
def browser(tmp_path_factory) -> Iterator:
    with sync_playwright() as pw:
        ctx = pw.chromium.launch_persistent_context(
            str(tmp_path_factory.mktemp("chromium-profile")), executable_path=CHROMIUM, headless=True,
            args=FLAGS, viewport={"width": 1400, "height": 1000})
        ctx.set_default_timeout(15000)
        try:
            yield ctx
        finally:
            ctx.close()


@pytest.fixture(scope="module")
def page(browser, rig) -> Iterator[Page]:
    """The page opened with the token, as the operator would (URL#token=...)."""
    p = browser.new_page()
    errors: list[str] = []
    p.on("pageerror", lambda e: errors.append(str(e)))
    p.goto(f"{rig.url}#token={rig.token}")
    p.wait_for_function("() => window.pneuview && window.pneuview.commanding")
    assert "token" not in p.url  # taken out of the address bar
    yield p
    assert errors == []
    p.close()


def replies(page: Page) -> list[dict]:
    return page.evaluate("pneuview.replies")


def test_the_plots_update_and_the_window_is_adjustable(page, rig):
    page.wait_for_function("() => pneuview.rows > 200 && pneuview.draws > 3")
    chart = page.locator("#plot-position canvas")
    t1, shot1 = page.evaluate("pneuview.t[pneuview.t.length - 1]"), chart.screenshot()
    time.sleep(1.0)
    t2, shot2 = page.evaluate("pneuview.t[pneuview.t.length - 1]"), chart.screenshot()
    assert 0.5 < t2 - t1 < 3.0 and shot1 != shot2  # new data, and the canvas was redrawn
    st = rig.status()
    assert abs(t2 - st["loop"]["cycles"] * 1e-3) < 2.0  # the page is near the loop's own time
    page.select_option("#window", "2")
    page.wait_for_function("() => { const s = pneuview.charts[0].scales.x; return s.max - s.min < 2.05 }")
    span = page.evaluate("(() => { const s = pneuview.charts[0].scales.x; return s.max - s.min })()")
    assert 1.9 < span < 2.05
    page.select_option("#window", "10")
    assert page.inner_text("#daemon") == "daemon connected"
    assert int(page.inner_text("#loop tbody tr:first-child td:last-child")) > 1000  # loop stats shown


def test_a_move_from_the_page_moves_the_piston(page, rig):
    page.click("button[data-cmd=enable]")
    wait(lambda: rig.status().get("state") == "enabled", what="enabled")
    x0 = rig.status()["x"]
    target = 0.2 if x0 < 0.175 else 0.1
    page.fill("#move-position", f"{target * 1e3:g}")
    page.click("#move button[type=submit]")
    st = wait(lambda: (s := rig.status()).get("motion_done") and abs(s["x"] - target) < 0.002 and s,
              20, "the piston to reach the target")
    assert abs(st["x"] - x0) > 0.04  # it moved 50 mm
    assert any(r["ok"] and r["text"].startswith(f'move {{"position":{target:g}}}: ok') for r in replies(page))
    page.wait_for_function(f"() => Math.abs(pneuview.status.x - {target}) < 0.002")  # the page shows it too
    xs = page.evaluate("pneuview.cols.x.slice(-20)")
    assert all(abs(x - target * 1e3) < 2.0 for x in xs)  # and so does its position plot [mm]


def test_screenshot_of_the_scope_during_a_trajectory(page, rig, tmp_path_factory, capsys):
    page.fill("#trajectory-spec", "sine:amplitude=0.03,frequency=1")
    page.click("#trajectory button[type=submit]")
    wait(lambda: rig.status().get("mode") == "trajectory", what="the trajectory")
    time.sleep(3.0)
    out = Path(os.environ.get("PNEUSERVO_ARTIFACTS") or tmp_path_factory.mktemp("artifacts"))
    out.mkdir(parents=True, exist_ok=True)
    path = out / "view.png"
    page.screenshot(path=str(path), full_page=True)
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 50_000
    width = int.from_bytes(data[16:20], "big")
    assert width == 1400
    with capsys.disabled():
        print(f"\nview screenshot: {path}")


def test_quick_stop_from_the_page_reaches_the_safe_state(page, rig):
    if rig.status().get("mode") != "trajectory":
        page.click("#trajectory button[type=submit]")
        wait(lambda: rig.status().get("mode") == "trajectory", what="the trajectory")
    page.click("button.stop")
    st = wait(lambda: (s := rig.status()).get("state") == "disabled" and s, 10, "disabled after the quick stop")
    assert st["rig"]["voltage"] == 0.0 and st["rig"]["valve"] == SAFE_VALVE and st["u"] == 0.0
    assert any(r["ok"] and r["text"].startswith("quick-stop: ok") for r in replies(page))
    page.wait_for_function("() => document.getElementById('state').textContent === 'disabled'")
    page.wait_for_function("() => pneuview.cols.voltage.slice(-10).every((v) => v === 0)")  # safe on the scope


def test_a_page_without_the_token_is_read_only_and_its_commands_are_refused(browser, rig):
    p = browser.new_page()
    try:
        p.goto(rig.url)
        p.wait_for_function("() => window.pneuview && pneuview.rows > 0")
        assert p.inner_text("#access") == "read-only"
        assert p.locator("#controls button").count() >= 7
        assert all(b.is_disabled() for b in p.locator("#controls button").all())
        before = rig.status()["state"]
        reply = p.evaluate("pneuview.send('enable', {})")  # what a tampered page would send
        assert reply["http"] == 401 and not reply["ok"] and "no token" in reply["error"]
        p.fill("#token", "a-guessed-token")
        p.click("#auth button")
        p.wait_for_function("() => pneuview.replies.some((r) => r.text.includes('wrong token'))")
        assert p.inner_text("#access") == "read-only"
        reply = p.evaluate("pneuview.send('enable', {})")
        assert reply["http"] == 403 and "wrong token" in reply["error"]
        time.sleep(0.3)
        assert rig.status()["state"] == before  # nothing reached the drive
    finally:
        p.close()
