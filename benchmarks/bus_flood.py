"""A flood of bad frames against the loop's read phase, bounded and not (issue 11).

    python benchmarks/bus_flood.py [--duration S] [--rate N] [--out FILE]

Three runs of `pneuservo run --enable` against `pneuservo sim-plant` on udp_multicast, each in a
network namespace of its own, back to back: quiet; under a flood of random 32-byte frames on
the protocol's IDs (hal.bench.attack flood, ``--rate`` per second, all failing their CRC) with
the default drain bound (rig.e2e.max_rx_frames 16 per cycle); and the same flood with the bound
at 64 and lifted to 4096. Each run's read phase (Rig.read: drain, decode, E2E checks) is the loop's own
statistic over the whole run; the flood starts when the daemon's socket appears (a flood during
the start-up only delays the service) and covers the rest, all but about the first second. Reported: the read
phase's p50/p99/max, overruns, the largest tracking error while holding position, the frames
refused (per second: the flood's rate as it reached the loop; a Python sender on a loaded
machine reaches less than it asks for), and the sensor frames lost. The flood sender shares the
machine's two cores with the loop: that is part of what a flood costs.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from hal.bench.netns import NetNs

REPO = Path(__file__).resolve().parent.parent
PS = [sys.executable, "-m", "pneuservo.cli.main"]
RT = ["--realtime", "70"] if os.geteuid() == 0 else []
TOLERANT = ["--set", "safety.overrun_max=100000", "--set", "safety.sensor_timeout=0.25",
            "--set", "rig.sensor_timeout=0.25", "--set", "rig.watchdog_timeout=0.2"]


def last_json(text: str) -> dict:
    for line in reversed(text.strip().splitlines()):
        if line.startswith("{"):
            return json.loads(line)
    raise RuntimeError(f"no JSON in {text[-500:]!r}")


def one_run(duration: float, rate: float | None, max_rx: int) -> dict:
    with NetNs() as ns:
        dsp = ns.popen(PS + ["sim-plant", "-i", "udp_multicast", "-c", ns.group, *RT, *TOLERANT], cwd=REPO,
                       stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        work = Path(tempfile.mkdtemp(prefix="psflood-", dir="/tmp"))
        sock = work / "s.sock"
        run = ns.popen(PS + ["run", "-i", "udp_multicast", "-c", ns.group, "--socket", str(sock), "--enable",
                             "--duration", str(duration), "--set", f"rig.e2e.max_rx_frames={max_rx}", *TOLERANT,
                             "--set", f"daemon.state_directory={work}"],  # not the user's fault history
                       cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        flood = None
        if rate:  # once the loop runs (its service answers): a flood at start-up only slows the start
            end = time.monotonic() + 120
            while not sock.exists() and run.poll() is None and time.monotonic() < end:
                time.sleep(0.05)
            flood = ns.popen([sys.executable, "-m", "hal.bench.attack", "-c", ns.group, "flood", "--rate", str(rate),
                              "--duration", str(duration + 2)], cwd=REPO, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
        out, err = run.communicate(timeout=duration + 180)
        sent = {}
        if flood is not None:  # it outlasts the run by a little: the whole loop ran under it
            fout, _ = flood.communicate(timeout=60)
            sent = last_json(fout)
        dsp.send_signal(signal.SIGTERM)
        dsp.communicate(timeout=20)
    shutil.rmtree(work, ignore_errors=True)
    run = subprocess.CompletedProcess(run.args, run.returncode, out, err)
    if run.returncode != 0 and "{" not in run.stdout:
        raise RuntimeError(f"pneuservo run failed: {run.stderr.strip()[-800:]}")
    final = last_json(run.stdout)
    read = final["loop"]["phases"]["read"]
    rig = final["rig"]
    return {"flood_rate": rate or 0, "max_rx_frames": max_rx, "read_p50_us": read["p50"] * 1e6,
            "read_p99_us": read["p99"] * 1e6, "read_max_us": read["max"] * 1e6,
            "overruns": final["loop"]["overruns"], "cycles": final["loop"]["cycles"],
            "max_error_mm": (final.get("tracking") or {}).get("max_error", float("nan")) * 1e3,
            "state": final["state"], "faults": sorted({f["name"] for f in final["faults"]}),
            "refused": rig["refused"], "refused_per_s": sum(rig["refused"].values()) / final["t"],
            "sensor_lost": rig["lost"], "sensor_frames": rig["frames"],
            "flood_sent": sent.get("sent", 0), "flood_achieved_per_s": sent.get("rate", 0.0)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--duration", type=float, default=5.0)
    p.add_argument("--rate", type=float, default=38000.0)
    p.add_argument("--out", default=str(REPO / "benchmarks" / "bus_flood.json"))
    args = p.parse_args(argv)
    runs = [one_run(args.duration, None, 16), one_run(args.duration, args.rate, 16),
            one_run(args.duration, args.rate, 64), one_run(args.duration, args.rate, 4096)]
    quiet = runs[0]["read_p99_us"]
    for r in runs:
        r["read_p99_over_quiet"] = r["read_p99_us"] / quiet if quiet else None
    rep = {"duration_s": args.duration, "runs": runs, "load_average": os.getloadavg()}
    Path(args.out).write_text(json.dumps(rep, indent=1) + "\n")
    for r in runs:
        print(f"flood {r['flood_rate']:>7.0f}/s  max_rx {r['max_rx_frames']:>4}:  read p50 {r['read_p50_us']:6.0f} us  "
              f"p99 {r['read_p99_us']:6.0f} us ({r['read_p99_over_quiet']:.1f}x quiet)  max {r['read_max_us']:6.0f} us  "
              f"overruns {r['overruns']}  max error {r['max_error_mm']:.2f} mm  lost {r['sensor_lost']}  "
              f"refused {r['refused_per_s']:.0f}/s (flood sent {r['flood_achieved_per_s']:.0f}/s)  faults {r['faults']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
