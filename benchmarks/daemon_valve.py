"""The valve in the daemon over minutes: the 20 mm 1 Hz sine about 250 mm, two laws side by side.

    python -m benchmarks.daemon_valve [--duration 120] [--noise 1e-5] [--out FILE.md]   # about 2.5 minutes

Offline (benchmarks/valve_life.py) none of seeds 0-7 rang within 90 s, but the daemon's loop about
250 mm, with 10 um of position noise, went from 8-20 switchings a second to 125 after 50-90 s:
beta^ crept up on the S3 of the sine's reversals, where friction holds the piston against u,
and D^ and beta^ ran to their bounds once the S3 loop rang (docs/control.md 4.7). This runs it as
a user would: `pneuservo run` on the built-in simulated rig (one per law, each pinned to its own
CPU, both at once, so that both see the same machine), then through `pneuservo ctl` move 0.25
--wait, record start, trajectory 'sine:amplitude=0.02,frequency=1', and record stop after
--duration s. From each recording, while enabled: the valve's switchings a second, the RMS of
x_ref - x, and the medians of beta^ and D^ per --window, and over the whole run. The laws: the
shipped one and ``--base`` (default: beta^ learning at any speed, 4.6's law).
"""

from __future__ import annotations

import argparse
import os
import shlex
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.tables import emit
from pneuservo.config.loader import load as load_config
from pneuservo.daemon.drive import DriveState
from pneuservo.daemon.loop import STATE_CODES
from pneuservo.daemon.telemetry import load

SINE = "sine:amplitude=0.02,frequency=1"
BASE = "controller.mdsc.beta_speed=0"
PNEUSERVO = [sys.executable, "-m", "pneuservo.cli.main"]


def start(d: Path, cpu: int, noise: float, overrides: list[str]) -> subprocess.Popen:
    sets = [f"telemetry.directory={d}", f"daemon.state_directory={d}", f"realtime.cpus=[{cpu}]",
            f"simulator.sensor.noise={noise!r}", *overrides]
    argv = [*PNEUSERVO, "run", "--socket", str(d / "s.sock"), *(a for s in sets for a in ("--set", s)), "--enable"]
    proc = subprocess.Popen(argv, stdout=open(d / "run.out", "w"), stderr=open(d / "run.err", "w"))
    deadline = time.monotonic() + 30
    while not ctl(d, "status", check=False):
        if proc.poll() is not None or time.monotonic() > deadline:
            raise SystemExit(f"daemon_valve: `pneuservo run` in {d} did not answer: {(d / 'run.err').read_text()[-2000:]}")
        time.sleep(0.2)
    return proc


def ctl(d: Path, *args: str, check: bool = True) -> bool:
    r = subprocess.run([*PNEUSERVO, "ctl", "--socket", str(d / "s.sock"), *args], capture_output=True, text=True,
                       timeout=60)
    if check and r.returncode != 0:
        raise SystemExit(f"daemon_valve: `pneuservo ctl {shlex.join(args)}` failed: {r.stderr.strip()}")
    return r.returncode == 0


def figures(rec: np.ndarray, window: float, duration: float) -> tuple[list[str], str]:
    """Per window and over the first ``duration`` s: 'switchings/s / RMS mm / beta^ / D^'."""
    on = rec[rec["state"] == STATE_CODES[DriveState.ENABLED]]
    on = on[on["t"] - on["t"][0] < duration]
    t = on["t"] - on["t"][0]
    sw = np.r_[0, np.diff(on["valve"]) != 0]
    e = on["x_ref"] - on["x"]

    def cell(m: np.ndarray, span: float) -> str:
        return (f"{sw[m].sum() / span:.1f} / {np.sqrt(np.mean(e[m] ** 2)) * 1e3:.3f} / "
                f"{np.median(on['beta'][m]):.2f} / {np.median(on['D'][m]):.0f}")

    n = int(duration // window + 1e-9)
    cells = [cell((t >= k * window) & (t < (k + 1) * window), window) for k in range(n)]
    return cells, cell(np.ones(t.size, bool), t[-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=120.0, help="seconds of sine (default 120)")
    ap.add_argument("--window", type=float, default=20.0, help="seconds per column (default 20)")
    ap.add_argument("--noise", type=float, default=1e-5, help="position noise RMS [m] (default 1e-5)")
    ap.add_argument("--base", default=BASE, help=f"the other law, as --set overrides split by spaces (default {BASE})")
    ap.add_argument("--out", type=Path, help="also write the table to this markdown file")
    args = ap.parse_args(argv)
    if len(os.sched_getaffinity(0)) < 2:
        raise SystemExit("daemon_valve: needs 2 CPUs, one per daemon")
    t0 = time.time()
    laws = ((f"base ({args.base})", args.base.split()), ("shipped", []))
    with tempfile.TemporaryDirectory(prefix="daemon_valve-") as tmp:
        dirs = [Path(tmp) / str(i) for i in range(len(laws))]
        procs = []
        try:
            for i, (d, (_, over)) in enumerate(zip(dirs, laws)):
                d.mkdir()
                procs.append(start(d, i, args.noise, over))
            for d in dirs:
                ctl(d, "move", "0.25", "--wait", "--wait-timeout", "30")
            for d in dirs:  # the sine first: every recorded sample is the sine's
                ctl(d, "trajectory", SINE)
                ctl(d, "record", "start", "sine.npy")
            time.sleep(args.duration)
            for d in dirs:
                ctl(d, "record", "stop")
        finally:
            for p in procs:
                p.send_signal(signal.SIGTERM)
            for p in procs:
                p.wait(timeout=60)
        time.sleep(0.2)
        rows = [(name, *figures(load(d / "sine.npy"), args.window, args.duration)) for d, (name, _) in zip(dirs, laws)]
    n = len(rows[0][1])
    k = load_config(None, ()).axis.linear()
    head = " | ".join(f"{k * args.window:g}-{(k + 1) * args.window:g} s" for k in range(n))
    lines = [f"# The daemon's valve about 250 mm over {args.duration:g} s, {args.noise * 1e6:g} um position noise",
             "", "Each cell: switchings a second / RMS error [mm] / median beta^ / median D^, while enabled "
             f"(beta0 = A/K1 = {k.A / k.K1:.2f}).", "", f"| law | {head} | whole run |", "|---|" + "---|" * (n + 1)]
    lines += [f"| {name} | {' | '.join(cells)} | {whole} |" for name, cells, whole in rows]
    lines += ["", f"{time.time() - t0:.0f} s, `python -m benchmarks.daemon_valve{' '.join([''] + (argv or sys.argv[1:]))}`."]
    return emit(lines, args.out)


if __name__ == "__main__":
    raise SystemExit(main())
