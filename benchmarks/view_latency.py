"""Does the live view slow the loop? Its p99 wake latency with the page open and with it closed.

A benchmark, not a test: it measures this machine (a shared 2-core KVM guest, so expect
stalls of about 1 ms that no process here causes; compare the conditions, not the values).

    python benchmarks/view_latency.py                 # 20 s per run, 2 repeats of each: ~3 min
    python benchmarks/view_latency.py --quick         # 5 s, 1 repeat: smoke run

Each run is a fresh ``pneuservo run`` on the in-process simulated rig (real-time measures as
configured: SCHED_FIFO as root), enabled and tracking a 30 mm, 1 Hz sine. Runs alternate:
- closed: nothing else;
- open: ``pneuservo view`` plus headless Chromium (Playwright) showing the page with the
  token, 10 s window, all five plots redrawing at 10 Hz, for the whole window;
- busy (the control): no view, but a nice-19 Python busy loop (one core's worth), to tell
  what the view does from what any CPU load does to this VM (a busy vCPU is not halted by
  the hypervisor, which can make a loaded machine's tail shorter than an idle one's).
Once the condition is set up, the daemon records the window (``record start``/``stop``:
every cycle's wake latency, the loop's own measurement); the figures are
- window: p50/p99/p99.9/max of those per-cycle wake latencies, and the overruns in it;
- status: the daemon's status loop statistics (``ctl status`` -> loop.wake_p99), which
  cover the whole run since start-up (a few seconds more than the window);
plus the CPU the view process used per wall second. Results: a table on stdout and
benchmarks/view_latency.json.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
from pneuservo.cli.ctl import Client  # noqa: E402
from pneuservo.daemon.telemetry import load  # noqa: E402
from pneuservo.errors import CommandError  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from rt_env import finish, provenance  # noqa: E402

OUT = Path(__file__).with_name("view_latency.json")
PNEUSERVO = [sys.executable, "-m", "pneuservo.cli.main"]
TRAJECTORY = "sine:amplitude=0.03,frequency=1"
CALM = ["--set", "safety.overrun_max=1000"]  # a stall of the VM must not quick-stop the motion
CONDITIONS = ("closed", "open", "busy")
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def ctl(sock: Path, name: str, args: dict | None = None) -> dict:
    c = Client(sock, 5.0)
    try:
        reply, _ = c.request(name, args)
    finally:
        c.close()
    if not reply.get("ok"):
        raise CommandError(f"{name}: {reply.get('error')}")
    return reply.get("result") or {}


def wait_status(sock: Path, proc: subprocess.Popen, timeout: float = 30.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(proc.communicate()[1][-2000:])
        try:
            return ctl(sock, "status")
        except CommandError:
            time.sleep(0.1)
    raise RuntimeError("the daemon did not come up")


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / 100.0  # utime + stime, in clock ticks (USER_HZ 100)


def us_quantiles(lat: np.ndarray) -> dict[str, float]:
    """Upper edges of 1 us bins, LoopStats' convention."""
    s = np.sort(lat)
    out = {}
    for name, q in (("p50", 0.5), ("p99", 0.99), ("p99.9", 0.999)):
        out[name] = math.ceil(s[max(0, math.ceil(q * s.size) - 1)] * 1e6 - 1e-9)
    out["max"] = round(float(s[-1]) * 1e6, 1)
    return out


def one_run(condition: str, seconds: float, pw: Any, tmp: Path) -> dict:
    d = Path(tempfile.mkdtemp(prefix="psvl-", dir="/tmp"))
    sock = d / "s.sock"
    daemon = subprocess.Popen(PNEUSERVO + ["run", "--socket", str(sock), *CALM,
                                             "--set", f"telemetry.directory={d}", "--set", f"daemon.state_directory={d}"],
                              cwd=REPO,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    view = browser = hog = None
    try:
        wait_status(sock, daemon)
        time.sleep(0.5)  # the drive leaves INIT once the rig answers
        ctl(sock, "enable")
        ctl(sock, "trajectory", {"spec": TRAJECTORY})
        if condition == "busy":
            hog = subprocess.Popen([sys.executable, "-c", "import os\nos.nice(19)\nwhile True: pass"])
        if condition == "open":
            view = subprocess.Popen(PNEUSERVO + ["view", "--socket", str(sock), "--port", "0"], cwd=REPO,
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            info = json.loads(view.stdout.readline())
            tok = Path(info["token_file"]).read_text().strip()
            browser = pw.chromium.launch_persistent_context(str(tmp / f"profile-{time.monotonic_ns()}"),
                                                            executable_path="/usr/bin/chromium", headless=True,
                                                            args=FLAGS, viewport={"width": 1400, "height": 1000})
            page = browser.new_page()
            page.goto(f"{info['url']}#token={tok}")
            page.wait_for_function("() => window.pneuview && pneuview.commanding && pneuview.draws > 5",
                                   timeout=20000)
            cpu0 = cpu_seconds(view.pid)
        t0 = time.monotonic()
        ctl(sock, "record", {"action": "start", "path": "window.npy"})
        time.sleep(seconds)
        ctl(sock, "record", {"action": "stop"})
        wall = time.monotonic() - t0
        status = ctl(sock, "status")
        out: dict[str, Any] = {"condition": condition}
        if view is not None:
            out["view_cpu"] = round((cpu_seconds(view.pid) - cpu0) / wall, 3)
            out["page_rows"] = page.evaluate("pneuview.rows")
        rec = load(d / "window.npy")
        out["window"] = {"cycles": int(rec.size), **us_quantiles(rec["wake_latency"]),
                         "overruns": int(rec["overruns"][-1] - rec["overruns"][0])}
        loop = status["loop"]
        out["status"] = {"cycles": loop["cycles"], "p50": round(loop["wake_p50"] * 1e6),
                         "p99": round(loop["wake_p99"] * 1e6), "p99.9": round(loop["wake_p999"] * 1e6),
                         "max": round(loop["wake_max"] * 1e6, 1), "overruns": loop["overruns"]}
        return out
    finally:
        if hog is not None:
            hog.kill()
            hog.wait()
        if browser is not None:
            browser.close()
        if view is not None:
            view.send_signal(signal.SIGTERM)
            view.communicate(timeout=20)
        daemon.send_signal(signal.SIGTERM)
        daemon.communicate(timeout=30)
        shutil.rmtree(d, ignore_errors=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="measured window per run (default 20 s)")
    ap.add_argument("--repeats", type=int, default=2, help="runs of each condition, alternating (default 2)")
    ap.add_argument("--quick", action="store_true", help="5 s, 1 repeat")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    meta = provenance("benchmarks/view_latency.py", sys.argv[1:])
    if args.quick:
        args.seconds, args.repeats = 5.0, 1
    from playwright.sync_api import sync_playwright

    runs = []
    with sync_playwright() as pw, tempfile.TemporaryDirectory() as tmp:
        for k in range(args.repeats):
            for condition in CONDITIONS[k % 3:] + CONDITIONS[:k % 3]:  # rotated: no condition always first
                r = one_run(condition, args.seconds, pw, Path(tmp))
                runs.append(r)
                print(f"{condition:6s} window p50/p99/p99.9/max {r['window']['p50']}/{r['window']['p99']}/"
                      f"{r['window']['p99.9']}/{r['window']['max']} us, overruns {r['window']['overruns']}; "
                      f"status p99 {r['status']['p99']} us"
                      + (f"; view CPU {r['view_cpu']:.1%}" if "view_cpu" in r else ""), flush=True)
    summary = {}
    for condition in CONDITIONS:
        rs = [r for r in runs if r["condition"] == condition]
        summary[condition] = {
            "window_p99_us": float(np.median([r["window"]["p99"] for r in rs])),
            "window_p999_us": float(np.median([r["window"]["p99.9"] for r in rs])),
            "status_p99_us": float(np.median([r["status"]["p99"] for r in rs])),
            "overruns": int(sum(r["window"]["overruns"] for r in rs)),
        }
    summary["open"]["view_cpu"] = float(np.median([r["view_cpu"] for r in runs if "view_cpu" in r]))
    result = {**finish(meta), "seconds": args.seconds, "repeats": args.repeats, "summary": summary, "runs": runs}
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"median p99 wake latency: closed {summary['closed']['window_p99_us']:g} us (status "
          f"{summary['closed']['status_p99_us']:g}), open {summary['open']['window_p99_us']:g} us (status "
          f"{summary['open']['status_p99_us']:g}), busy {summary['busy']['window_p99_us']:g} us (status "
          f"{summary['busy']['status_p99_us']:g}); view CPU {summary['open']['view_cpu']:.1%}; -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
