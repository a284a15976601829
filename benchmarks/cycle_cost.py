"""The cost of one control cycle, phase by phase, from the daemon loop's own statistics.

A benchmark, not a test: it measures this machine (shared and noisy: p99s are pessimistic).

    python benchmarks/cycle_cost.py                  # 10 000 cycles per controller and path, profiles: ~3 min
    python benchmarks/cycle_cost.py --quick          # smoke run: 500 cycles, no profile
    python benchmarks/cycle_cost.py --phase-cpu --no-profile --out /tmp/cc.json   # compute or preemption?

For each controller (pid, dsc, mdsc, ffopid) and each path, the daemon's loop runs as a user
runs it (benchmarks/daemon_runs.py: run_loop at SCHED_FIFO 50 on CPU 0, enabled, tracking a
50 mm 1 Hz sine):
- udp: the bus path, udp_multicast against `pneuservo sim-plant` in a network namespace:
  Rig.read() receives and checks the DSP's frames through python-can, Rig.write() encodes
  and sends the command; a frame that arrived in the spin's first half was already taken
  then (realtime.prefetch, Rig.prefetch), before the deadline and outside every phase;
- sim: the in-process simulated rig, whose read() also steps the emulated DSP and its
  nonlinear plant (which a real rig does not run).
The figures are Loop.run's LoopStats: p50/p99/p99.9/max of each phase (read, control,
write, telemetry, commands, housekeeping) and of the whole cycle (their sum, housekeeping
and the statistics' own record included), the compute from read to write (from the run's telemetry, per cycle) and the
deadline-to-write latency. report.json's cycle_whole_p99_us is the worst controller's whole
cycle on the bus path, housekeeping_p99_us the worst housekeeping p99 there.

The profile: py-spy samples the loop process at 1 kHz on each path (mdsc) and lists the top
functions of the cycle by own and inclusive time, the samples in Timer.wait (sleep and spin)
set apart.

Results: a table on stdout and benchmarks/cycle_cost.json.
"""

from __future__ import annotations

import argparse
import collections
import json
import re
import sys
import tempfile
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import daemon_runs
from rt_env import finish, provenance

OUT = Path(__file__).with_name("cycle_cost.json")
TARGET_US = 150.0
HOUSEKEEPING_TARGET_US = 30.0
KINDS = ("pid", "dsc", "mdsc", "ffopid")
PATHS = ("udp", "sim")
PROFILED = "mdsc"


def measure(cycles: int, paths: tuple[str, ...], log, phase_cpu: bool = False) -> dict[str, Any]:
    res: dict[str, Any] = {"cycles": cycles, "paths": {}, "phase_cpu": phase_cpu}
    for path in paths:
        rows = res["paths"][path] = {}
        for kind in KINDS:
            f = daemon_runs.run(path, cycles, controller=kind, phase_cpu=phase_cpu)
            rows[kind] = {"phases": f["phases"], "cycle": f["cycle"], "compute": f["compute"],
                          "write_latency": f["write"], "overruns": f["overruns"], "cycles": f["cycles"],
                          "missed": f["missed"], "cpu_per_s": round(f["cpu_per_s"], 4),
                          "placement": daemon_runs.placement_text(f["placement"]), "prefetch": f["prefetch"],
                          **{k: f[k] for k in ("dsp_max_late_ms", "dsp_watchdog_trips") if k in f}}
            log(f"{path} {kind}: cycle p50/p99 {f['cycle']['p50']:.0f}/{f['cycle']['p99']:.0f} us, housekeeping p99 "
                f"{f['phases']['housekeeping']['p99']:.0f} us, read/control/write p99 {f['phases']['read']['p99']:.0f}/"
                f"{f['phases']['control']['p99']:.0f}/{f['phases']['write']['p99']:.0f} us")
            if phase_cpu:  # the same phases in thread CPU time: a wall p99 far above it is not compute
                rows[kind]["phases_cpu"], rows[kind]["cycle_cpu"] = f["phases_cpu"], f["cycle_cpu"]
                log(f"  thread CPU p99 (wall p99), us: " + ", ".join(
                    f"{k} {f['phases_cpu'][k]['p99']:.0f} ({f['phases'][k]['p99']:.0f})" for k in f["phases"])
                    + f", cycle {f['cycle_cpu']['p99']:.0f} ({f['cycle']['p99']:.0f})")
    bus = res["paths"].get("udp") or next(iter(res["paths"].values()))
    worst = max(bus, key=lambda k: bus[k]["cycle"]["p99"])
    res["bus_path"] = "udp" if "udp" in res["paths"] else next(iter(res["paths"]))
    res["cycle_whole_p99_us"] = bus[worst]["cycle"]["p99"]
    res["cycle_whole_worst_controller"] = worst
    res["housekeeping_p99_us"] = max(r["phases"]["housekeeping"]["p99"] for r in bus.values())
    res["cycle_compute_p99_us"] = max(r["compute"]["p99"] for r in bus.values())
    return res


def profile(path: str, cycles: int) -> dict[str, Any]:
    """py-spy on the loop process (1 kHz sampling) while it runs ``path`` with PROFILED."""
    if daemon_runs.PY_SPY is None:
        return {"error": "py-spy not installed (pip install -e '.[bench]')"}
    with tempfile.TemporaryDirectory() as d:
        raw = Path(d) / "profile.txt"
        try:
            f = daemon_runs.run(path, cycles, controller=PROFILED, profile=raw)
        except RuntimeError as exc:
            return {"error": f"py-spy run failed: {exc}"}
        if not raw.exists():
            return {"error": "py-spy wrote no profile"}
        out = summarise_profile(raw.read_text())
    out["controller"], out["cycle_p99_us_under_profiler"] = PROFILED, f["cycle"]["p99"]
    return out


def summarise_profile(text: str, top: int = 15) -> dict[str, Any]:
    own: collections.Counter = collections.Counter()
    incl: collections.Counter = collections.Counter()
    total = plant = waiting = 0
    for line in text.splitlines():
        stack, _, n_s = line.rstrip().rpartition(" ")
        if "Loop.run " not in stack or not n_s.isdigit():
            continue
        n = int(n_s)
        frames = [re.sub(r":\d+\)$", ")", f) for f in stack.split(";")]
        frames = frames[next(i for i, f in enumerate(frames) if f.startswith("Loop.run ")):]
        if any(f.startswith(("Timer.wait ", "RealTime.sleep_until ")) for f in frames):
            waiting += n  # sleeping or spinning to the deadline (non-blocking samples tear the odd stack)
            continue
        total += n
        if any(f.startswith("EmulatedDSP.tick ") for f in frames):
            plant += n
        own[frames[-1]] += n
        for f in set(frames):
            incl[f] += n
    if not total:
        return {"error": "no samples inside Loop.run"}
    pct = lambda n: round(100 * n / total, 1)
    return {"samples": total, "plant_pct": pct(plant), "waiting_samples": waiting,
            "own": [{"function": f, "pct": pct(n)} for f, n in own.most_common(top)],
            "inclusive": [{"function": f, "pct": pct(n)} for f, n in incl.most_common(top)]}


def table(res: dict[str, Any]) -> str:
    lines = [f"cycle cost [us] from LoopStats, {res['cycles']} cycles per controller and path (p50 / p99)"]
    for path, kinds in res["paths"].items():
        lines.append(f"{path:14}" + "".join(f"{k:>16}" for k in kinds))
        first = next(iter(kinds.values()))
        for name in (*first["phases"], "cycle", "compute", "write_latency"):
            cells = []
            for r in kinds.values():
                f = r["phases"][name] if name in r["phases"] else r[name]
                cells.append(f"{f['p50']:7.0f} /{f['p99']:7.0f}")
            lines.append(f"  {name:12}" + "".join(cells))
    lines.append(f"bus path whole cycle p99 (worst controller, {res['cycle_whole_worst_controller']}): "
                 f"{res['cycle_whole_p99_us']:.0f} us; housekeeping p99 {res['housekeeping_p99_us']:.0f} us")
    for path, prof in (res.get("profile") or {}).items():
        if "own" in prof:
            lines.append(f"profile {path}: {prof['samples']} samples in the cycle, emulated plant {prof['plant_pct']} %")
            for e in prof["own"][:8]:
                lines.append(f"  {e['pct']:5.1f} %  {e['function']}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=10_000, help="cycles per controller and path")
    ap.add_argument("--no-udp", action="store_true", help="skip the bus path (no netns)")
    ap.add_argument("--no-profile", action="store_true", help="skip the py-spy profiles")
    ap.add_argument("--profile-cycles", type=int, default=10_000, help="cycles of the loop profiled per path")
    ap.add_argument("--quick", action="store_true", help="smoke run: 500 cycles, no profile")
    ap.add_argument("--phase-cpu", action="store_true",
                    help="run with realtime.phase_cpu: each phase's thread CPU time beside its wall time")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    meta = provenance("benchmarks/cycle_cost.py", argv)
    if args.quick:
        args.cycles, args.no_profile = 500, True
    if args.cycles < 100:
        ap.error("--cycles must be >= 100")
    paths = ("sim",) if args.no_udp else PATHS
    log = lambda s: print(s, file=sys.stderr, flush=True)
    res = measure(args.cycles, paths, log, args.phase_cpu)
    if not args.no_profile:
        res["profile"] = {p: profile(p, args.profile_cycles) for p in paths}
    res = {**finish(meta), **res}
    print(table(res))
    args.out.write_text(json.dumps(res, indent=1) + "\n")
    print(f"written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
