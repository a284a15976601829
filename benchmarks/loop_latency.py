"""The daemon loop's latency against cyclictest, like for like, idle and with the other core loaded.

A benchmark, not a test: it measures this machine (a shared 2-core KVM guest), hence ratios.

    python benchmarks/loop_latency.py                    # 30 000 cycles per run, 1 repeat: ~4 min
    python benchmarks/loop_latency.py --repeats 3        # medians of 3 repeats: ~11 min
    python benchmarks/loop_latency.py --quick            # smoke run: 1000 cycles, spins 0,200

Each repeat runs back to back, for the same number of 1 ms cycles, each at SCHED_FIFO 50
pinned to CPU 0:
- reference: ``cyclictest -m -p 50 -i 1000 -h 2000 -q -l N -a 0`` (Debian rt-tests), its
  histogram parsed;
- sim: the daemon's loop (benchmarks/daemon_runs.py: run_loop, as `pneuservo run`) on the
  in-process simulated rig, enabled, tracking a sine;
- udp: the same on udp_multicast against ``pneuservo sim-plant`` in a network namespace.
The loop's figures are Loop.run's own LoopStats:
- sleep: when its sleep returned, against the time it asked to wake (deadline - spin): what
  cyclictest measures of its own clock_nanosleep, so the like-for-like figure;
- wake: wake - deadline after the spin;
- write: deadline to the command written to the rig (wake latency + read + control + write):
  when the command leaves for the valve, the headline figure.
Percentiles are the upper edge of their 1 us bin for all (LoopStats' convention).
Overruns: the loop's own count, against cyclictest's wake-ups later than the loop's slack in
the same repeat (slack = period - the loop's whole-cycle p99: a sleep that much late makes
the loop miss its deadline), and the stall histogram (wake-ups later than 100 us ... 2 ms,
per 1e4, cyclictest's and the loop's wake latency from its telemetry).
Loaded: the same with a hog on CPU 1 (busy loop + 32 MiB copies; it ends by itself).
Spin sweep: realtime.spin = 0, 50, 100, 200 us on the in-process loop (shorter runs): the
loop's CPU time per wall second (getrusage) and the latencies it buys.

Results: a table on stdout and benchmarks/loop_latency.json.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import statistics
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the siblings, however this is run
import daemon_runs
from rt_env import LOOP_CPU, PRIORITY, RtWatch, beyond, cyclictest, finish, provenance

OUT = Path(__file__).with_name("loop_latency.json")
HOG_CPU = 1
KEYS = daemon_runs.KEYS
LATENCIES = ("sleep", "wake", "write")
PATHS = ("sim", "udp")
PERIOD_US = 1000.0
HOG = """
import os, sys, time
os.sched_setaffinity(0, {int(sys.argv[1])})
end = time.monotonic() + float(sys.argv[2])
a, b = bytearray(32 << 20), bytearray(32 << 20)
while time.monotonic() < end:
    for _ in range(20000):
        pass
    b[:] = a
"""


@contextlib.contextmanager
def hog(cpu: int, seconds: float) -> Iterator[subprocess.Popen]:
    """A CPU and memory hog pinned to ``cpu``: it exits by itself after ``seconds``; leaving
    the ``with`` block ends it earlier (by its own pid)."""
    proc = subprocess.Popen([sys.executable, "-c", HOG, str(cpu), f"{seconds:.1f}"])
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.terminate()
        proc.wait(10)


def ratios(loop: dict[str, float], ref: dict[str, float]) -> dict[str, float]:
    # 3 significant figures, not 3 decimals: a quiet loop against a stalled cyclictest is 0.027
    return {k: float(f"{loop[k] / ref[k]:.3g}") if ref[k] > 0 else math.inf for k in KEYS}


def compare(ref: dict[str, Any], loop: dict[str, Any]) -> dict[str, Any]:
    """One loop run against the cyclictest of its repeat: ratios of each latency, overruns
    against cyclictest's wake-ups beyond the loop's slack, the stall histogram."""
    n_ref = max(ref["cycles"], 1)
    slack = PERIOD_US - loop["cycle"]["p99"]
    late = beyond(ref, slack)
    return {"ratio": {k: ratios(loop[k], ref) for k in LATENCIES},
            "slack_us": round(slack, 1), "cyclictest_beyond_slack": late,
            "cyclictest_beyond_slack_per_1e4": round(1e4 * late / n_ref, 2),
            "overruns_per_1e4": round(loop["overruns_per_1e4"], 2),
            "stalls_per_1e4": {"cyclictest": {str(e): round(1e4 * beyond(ref, e) / n_ref, 2)
                                              for e in daemon_runs.STALLS_US},
                               "loop_wake": loop["wake_beyond_us_per_1e4"]}}


def scenario(cycles: int, repeats: int, loaded: bool, paths: tuple[str, ...], log) -> dict[str, Any]:
    """Repeats of (cyclictest, each loop path), back to back; each loop compared with the
    cyclictest of its own repeat; medians over the repeats."""
    runs: list[dict[str, Any]] = []
    for r in range(repeats):
        bound = (1 + len(paths)) * (cycles / 1000 + 40)  # the runs with their start-up, generously
        with (hog(HOG_CPU, bound) if loaded else contextlib.nullcontext()):
            time.sleep(0.5 if loaded else 0.0)  # the hog running before the measurement starts
            rep: dict[str, Any] = {"cyclictest": cyclictest(cycles)}
            for p in paths:
                rep[p] = daemon_runs.run(p, cycles)
                rep[f"{p}_vs_cyclictest"] = compare(rep["cyclictest"], rep[p])
        runs.append(rep)
        log(f"{'loaded' if loaded else 'idle'} repeat {r + 1}/{repeats}: cyclictest p99 "
            f"{rep['cyclictest']['p99']:.0f} us; " + "; ".join(
                f"{p} sleep/wake/write p99 {rep[p]['sleep']['p99']:.0f}/{rep[p]['wake']['p99']:.0f}/"
                f"{rep[p]['write']['p99']:.0f} us, cycle p99 {rep[p]['cycle']['p99']:.0f} us, "
                f"overruns {rep[p]['overruns']}" for p in paths))
    return {"runs": runs, "median": medians(runs, paths)}


def _med(values: list[float]) -> float:
    return round(statistics.median(values), 3)


def medians(runs: list[dict[str, Any]], paths: tuple[str, ...]) -> dict[str, Any]:
    """Medians over the repeats: of each figure, and of the per-repeat ratios and counts."""
    ct = [r["cyclictest"] for r in runs]
    out: dict[str, Any] = {"cyclictest": {k: _med([c[k] for c in ct]) for k in (*KEYS, "late_per_1e4")}}
    for p in paths:
        lp = [r[p] for r in runs]
        cmp_ = [r[f"{p}_vs_cyclictest"] for r in runs]
        m: dict[str, Any] = {lat: {k: _med([x[lat][k] for x in lp]) for k in KEYS} for lat in LATENCIES}
        m["ratio"] = {lat: {k: _med([c["ratio"][lat][k] for c in cmp_]) for k in KEYS} for lat in LATENCIES}
        m["cycle"] = {k: _med([x["cycle"][k] for x in lp]) for k in KEYS}
        m["compute"] = {k: _med([x["compute"][k] for x in lp]) for k in KEYS}
        m["phases_p99"] = {ph: _med([x["phases"][ph]["p99"] for x in lp]) for ph in lp[0]["phases"]}
        for k in ("overruns_per_1e4", "cyclictest_beyond_slack_per_1e4", "slack_us"):
            m[k] = _med([c[k] for c in cmp_])
        m["cpu_per_s"] = _med([x["cpu_per_s"] for x in lp])
        out[p] = m
    return out


def spin_sweep(cycles: int, spins: list[float], log) -> list[dict[str, Any]]:
    rows = []
    for s in spins:
        f = daemon_runs.run("sim", cycles, s)
        rows.append({"spin_us": s, "cycles": f["cycles"], "cpu_per_s": round(f["cpu_per_s"], 4),
                     **{lat: f[lat] for lat in LATENCIES}, "overruns_per_1e4": f["overruns_per_1e4"]})
        log(f"spin {s:g} us: cpu {f['cpu_per_s'] * 100:.1f} % of a core, sleep p99 {f['sleep']['p99']:.0f}, "
            f"wake p99 {f['wake']['p99']:.0f}, write p99 {f['write']['p99']:.0f} us")
    return rows


def measure(cycles: int, repeats: int, spins: list[float], spin_cycles: int, paths: tuple[str, ...],
            log=print) -> dict[str, Any]:
    try:
        cpuidle = Path("/sys/devices/system/cpu/cpuidle/current_driver").read_text().strip()
    except OSError:
        cpuidle = "none"
    result: dict[str, Any] = {"cpuidle": cpuidle, "cycles": cycles, "repeats": repeats, "paths": list(paths),
                              "priority": PRIORITY, "loop_cpu": LOOP_CPU, "hog_cpu": HOG_CPU,
                              "period_us": PERIOD_US, "spin_us": daemon_runs.SPIN_US}
    watch = RtWatch()
    try:
        result["idle"] = scenario(cycles, repeats, False, paths, log)
        result["loaded"] = scenario(cycles, repeats, True, paths, log)
        result["spin"] = spin_sweep(spin_cycles, spins, log) if spins else []
        result["spin_cycles"] = spin_cycles
    finally:
        seen = watch.stop()
    # other sessions' real-time processes seen during the run, with the seconds each was seen
    result["foreign_rt_seconds"] = dict(sorted(seen.items(), key=lambda kv: -kv[1]))
    return result


def table(res: dict[str, Any]) -> str:
    lines = [f"latency [us], median of {res['repeats']} repeats of {res['cycles']} cycles (ratio to cyclictest)"]
    lines.append(f"{'':26}{'p50':>8}{'p99':>8}{'p99.9':>9}{'max':>9}")
    for sc in ("idle", "loaded"):
        m = res[sc]["median"]
        c = m["cyclictest"]
        lines.append(f"{sc + ' cyclictest':26}{c['p50']:8.0f}{c['p99']:8.0f}{c['p99.9']:9.0f}{c['max']:9.0f}")
        for p in res["paths"]:
            for lat in LATENCIES:
                f, r = m[p][lat], m[p]["ratio"][lat]
                lines.append(f"{sc + ' ' + p + ' ' + lat:26}{f['p50']:8.0f}{f['p99']:8.0f}{f['p99.9']:9.0f}"
                             f"{f['max']:9.0f}   ({r['p99']:.2f} at p99, {r['p99.9']:.2f} at p99.9)")
            lines.append(f"{'':26}overruns {m[p]['overruns_per_1e4']:.2f} / 1e4, cyclictest beyond the slack "
                         f"({m[p]['slack_us']:.0f} us) {m[p]['cyclictest_beyond_slack_per_1e4']:.2f} / 1e4")
    for r in res["spin"]:
        lines.append(f"spin {r['spin_us']:4.0f} us: cpu {r['cpu_per_s'] * 100:5.1f} %, sleep p99 {r['sleep']['p99']:.0f}, "
                     f"wake p99 {r['wake']['p99']:.0f}, write p99 {r['write']['p99']:.0f} us")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=30_000, help="1 ms cycles per run (default 30000 = 30 s)")
    ap.add_argument("--repeats", type=int, default=1, help="back-to-back repeats (medians are quoted)")
    ap.add_argument("--spins", default="0,50,100,200", help="spin settings [us] for the CPU-cost sweep")
    ap.add_argument("--spin-cycles", type=int, default=10_000, help="cycles per spin-sweep run")
    ap.add_argument("--no-udp", action="store_true", help="skip the udp_multicast loop (no netns)")
    ap.add_argument("--quick", action="store_true", help="smoke run: 1000 cycles, 1 repeat, spins 0,200")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    meta = provenance("benchmarks/loop_latency.py", argv)
    if args.quick:
        args.cycles, args.repeats, args.spins, args.spin_cycles = 1000, 1, "0,200", 1000
    spins = [float(s) for s in args.spins.split(",") if s.strip()]
    if args.cycles < 100 or args.repeats < 1 or args.spin_cycles < 100:
        ap.error("--cycles and --spin-cycles must be >= 100 and --repeats >= 1")
    paths = ("sim",) if args.no_udp else PATHS
    res = measure(args.cycles, args.repeats, spins, args.spin_cycles, paths,
                  log=lambda s: print(s, file=sys.stderr, flush=True))
    res = {**finish(meta), **res}
    print(table(res))
    args.out.write_text(json.dumps(res, indent=1) + "\n")
    print(f"written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
