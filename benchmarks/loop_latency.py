"""The daemon loop's wake-up latency against cyclictest, idle and with the other core loaded.

A benchmark, not a test: it measures this machine (a shared 2-core KVM guest), hence ratios.

    python benchmarks/loop_latency.py                    # 30 000 cycles per run, 3 repeats: ~10 min
    python benchmarks/loop_latency.py --cycles 5000      # what benchmarks/run_all.py runs by default
    python benchmarks/loop_latency.py --quick            # smoke run: 300 cycles, 1 repeat

Each repeat runs back to back, for the same number of 1 ms cycles, each at SCHED_FIFO 50
pinned to CPU 0:
- reference: ``cyclictest -m -p 50 -i 1000 -h 2000 -q -l N -a 0`` (Debian rt-tests), its
  histogram parsed;
- sim: ``pneuservo run`` on the in-process simulated rig, enabled, tracking a sine;
- sim_dma: the same while this process holds /dev/cpu_dma_latency at 0, as cyclictest does;
- udp: ``pneuservo run -i udp_multicast`` against ``pneuservo sim-plant`` (SCHED_FIFO 40,
  CPU 1) in a private network namespace (hal.bench.netns), same trajectory.
The loop's figures are its own LoopStats (the JSON summary ``pneuservo run`` prints): wake
latency = wake - deadline after the sleep and the spin, cyclictest's after clock_nanosleep.
Percentiles are the upper edge of their 1 us bin for both (LoopStats' convention). cyclictest
holds /dev/cpu_dma_latency at 0 while it runs; the daemon does not (hence sim_dma).
Loaded: the same with a hog on CPU 1 (busy loop + 32 MiB copies; it ends by itself). Overruns
per 1e4 cycles are the loop's, classified from its telemetry. Spin sweep: realtime.spin = 0,
50, 100, 200 us on the in-process loop: its CPU time per wall second (getrusage, the summary's
``cpu``) and the latency tail it buys.

Results: a table on stdout and benchmarks/loop_latency.json.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))  # rt_env, beside this file, however it is run
from rt_env import LOOP_CPU, PRIORITY, RtWatch, cyclictest, dma_latency_zero, machine

REPO = Path(__file__).resolve().parent.parent
OUT = Path(__file__).with_name("loop_latency.json")
PNEUSERVO = [sys.executable, "-m", "pneuservo.cli.main"]
HOG_CPU = 1
DSP_PRIORITY = 40  # sim-plant: below the loop, above the hog and everything SCHED_OTHER
TRAJECTORY = "sine:amplitude=0.05,frequency=1"
KEYS = ("p50", "p99", "p99.9", "max")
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


# -- the daemon's loop ------------------------------------------------------------------

def run_args(cycles: int, spin_us: float) -> list[str]:
    return ["run", "--duration", f"{cycles / 1000:g}", "--trajectory", TRAJECTORY,
            "--set", f"realtime.priority={PRIORITY}", "--set", f"realtime.cpus=[{LOOP_CPU}]",
            "--set", f"realtime.spin={spin_us * 1e-6:g}",
            "--set", "safety.overrun_max=100000"]  # a burst of host stalls must not stop the measurement


def last_json(text: str) -> dict:
    for line in reversed(text.strip().splitlines()):
        if line.startswith("{"):
            return json.loads(line)
    raise RuntimeError(f"pneuservo run printed no summary: {text[-500:]!r}")


def classify_overruns(record: Path) -> dict[str, Any]:
    """From the run's telemetry: each overrun is a wake more than a period late (the process
    did not run: a stall or preemption while it slept or spun), or a cycle that started late
    because the previous one's work ran past the deadline (or was preempted during it)."""
    import numpy as np

    a = np.load(record)
    idx = np.flatnonzero(np.diff(a["overruns"], prepend=0.0) > 0)
    late = a["wake_latency"][idx] > 1e-3
    work = a["t_read"] + a["t_control"] + a["t_write"]
    before = idx[~late] - 1
    prev = work[before[before >= 0]]
    return {"late_wake": int(late.sum()), "in_cycle": int((~late).sum()),
            "late_wake_max_us": round(float(a["wake_latency"][idx][late].max() * 1e6), 0) if late.any() else 0.0,
            "prev_work_max_us": round(float(prev.max() * 1e6), 1) if prev.size else 0.0,
            "first_at_s": round(float(a["t"][idx[0]]), 3) if idx.size else None}


def loop_figures(summary: dict, cycles_asked: int) -> dict[str, Any]:
    """The loop's own LoopStats, in us."""
    loop = summary["loop"]
    lat = loop["wake_latency"]
    n = loop["cycles"]
    out: dict[str, Any] = {"cycles": n, **{k: round(lat[k] * 1e6, 3) for k in KEYS}}
    out["overruns"] = loop["overruns"]
    out["missed"] = loop["missed"]
    out["overruns_per_1e4"] = 1e4 * loop["overruns"] / max(n, 1)
    out["cpu_per_s"] = summary["cpu"]
    out["compute_p99_us"] = {k: round(v["p99"] * 1e6, 1) for k, v in loop["phases"].items()}
    out["cycle_p99_us"] = round(loop["cycle"]["p99"] * 1e6, 1)
    out["cycle_p999_us"] = round(loop["cycle"]["p99.9"] * 1e6, 1)
    out["final_state"] = summary.get("state")
    if n < 0.9 * cycles_asked:
        out["warning"] = f"only {n} of {cycles_asked} cycles ran"
    return out


def loop_sim(cycles: int, spin_us: float = 200.0) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as d:
        extra = ["--socket", f"{d}/s.sock", "--set", f"telemetry.directory={d}", "--record", "run.npy"]
        res = subprocess.run(PNEUSERVO + run_args(cycles, spin_us) + extra, cwd=REPO, capture_output=True,
                             text=True, timeout=cycles / 1000 + 90, check=False)
        if res.returncode != 0:
            raise RuntimeError(f"pneuservo run (sim) failed: {res.stderr.strip()[-800:]}")
        out = loop_figures(last_json(res.stdout), cycles)
        out["overrun_kinds"] = classify_overruns(Path(d) / "run.npy")
    return out


def loop_udp(cycles: int, spin_us: float = 200.0) -> dict[str, Any]:
    from hal.bench.netns import NetNs

    with tempfile.TemporaryDirectory() as d, NetNs() as ns:
        err = Path(d) / "sim-plant.err"
        with open(err, "w") as f:  # a file, not a pipe: nobody reads it while the loop runs
            dsp = ns.popen(["taskset", "-c", str(HOG_CPU)] + PNEUSERVO +
                           ["sim-plant", "-i", "udp_multicast", "-c", ns.group, "--realtime", str(DSP_PRIORITY)],
                           cwd=REPO, stdout=subprocess.PIPE, stderr=f, text=True)
        t_end = time.monotonic() + 30
        while "serving" not in err.read_text():  # "sim-plant: serving on ..." once its bus is open
            if dsp.poll() is not None or time.monotonic() > t_end:
                raise RuntimeError(f"sim-plant did not start: {err.read_text()[-500:]}")
            time.sleep(0.05)
        res = ns.run(PNEUSERVO + run_args(cycles, spin_us) + ["-i", "udp_multicast", "-c", ns.group,
                                                             "--socket", f"{d}/s.sock", "--set", f"telemetry.directory={d}", "--record", "run.npy"],
                     cwd=REPO, capture_output=True, text=True, timeout=cycles / 1000 + 90)
        dsp.send_signal(signal.SIGTERM)
        dsp_out, _ = dsp.communicate(timeout=20)
        if res.returncode != 0:
            raise RuntimeError(f"pneuservo run (udp_multicast) failed: {res.stderr.strip()[-800:]}")
        summary = last_json(res.stdout)
        out = loop_figures(summary, cycles)
        out["overrun_kinds"] = classify_overruns(Path(d) / "run.npy")
    out["frames"], out["lost"] = summary["rig"]["frames"], summary["rig"]["lost"]
    try:
        out["dsp_watchdog_trips"] = last_json(dsp_out).get("watchdog_trips")
    except RuntimeError:
        pass
    return out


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


# -- the measurements -------------------------------------------------------------------

def median_figures(runs: list[dict[str, Any]]) -> dict[str, float]:
    keys = [k for k in runs[0] if isinstance(runs[0][k], (int, float)) and not isinstance(runs[0][k], bool)]
    return {k: statistics.median(r[k] for r in runs) for k in keys}


def ratios(loop: dict[str, float], ref: dict[str, float]) -> dict[str, float]:
    return {k: round(loop[k] / ref[k], 3) if ref[k] > 0 else math.inf for k in KEYS}


def scenario(cycles: int, repeats: int, loaded: bool, udp: bool, log) -> dict[str, Any]:
    """Repeats of (cyclictest, sim loop, udp loop), back to back; medians over repeats, and
    the median of the per-repeat ratios (each against the cyclictest of the same repeat)."""
    per: dict[str, list[dict]] = {"cyclictest": [], "sim": [], "sim_dma": [], "udp": []}
    for r in range(repeats):
        bound = 3 * (cycles / 1000) + 3 * 15 + 30  # the three runs with their start-up, generously
        with (hog(HOG_CPU, bound) if loaded else contextlib.nullcontext()):
            time.sleep(0.5 if loaded else 0.0)  # the hog running before the measurement starts
            per["cyclictest"].append(cyclictest(cycles))
            per["sim"].append(loop_sim(cycles))
            with dma_latency_zero() as held:  # the loop on cyclictest's footing
                if held:
                    per["sim_dma"].append(loop_sim(cycles))
            if udp:
                per["udp"].append(loop_udp(cycles))
        log(f"{'loaded' if loaded else 'idle'} repeat {r + 1}/{repeats}: " + ", ".join(
            f"{k} p99 {v[-1]['p99']:.0f} us" for k, v in per.items() if v))
    out: dict[str, Any] = {"runs": per}
    for k, v in per.items():
        if v:
            out[k] = median_figures(v)
    for k in ("sim", "sim_dma", "udp"):
        if per[k]:
            rs = [ratios(a, b) for a, b in zip(per[k], per["cyclictest"])]
            out[f"ratio_{k}"] = {q: statistics.median(r[q] for r in rs) for q in KEYS}
    return out


def spin_sweep(cycles: int, spins: list[float], log) -> list[dict[str, Any]]:
    rows = []
    for s in spins:
        f = loop_sim(cycles, s)
        rows.append({"spin_us": s, "cpu_per_s": round(f["cpu_per_s"], 4),
                     **{k: f[k] for k in KEYS}, "overruns_per_1e4": f["overruns_per_1e4"]})
        log(f"spin {s:g} us: cpu {f['cpu_per_s'] * 100:.1f} % of a core, p50 {f['p50']:.0f} "
            f"p99 {f['p99']:.0f} p99.9 {f['p99.9']:.0f} max {f['max']:.0f} us")
    return rows


def measure(cycles: int, repeats: int, spins: list[float], udp: bool = True, log=print) -> dict[str, Any]:
    t0 = time.monotonic()
    try:
        cpuidle = Path("/sys/devices/system/cpu/cpuidle/current_driver").read_text().strip()
    except OSError:
        cpuidle = "none"
    result: dict[str, Any] = {"machine": machine(), "cpuidle": cpuidle, "cycles": cycles, "repeats": repeats,
                              "priority": PRIORITY, "loop_cpu": LOOP_CPU, "hog_cpu": HOG_CPU}
    watch = RtWatch()
    try:
        result["idle"] = scenario(cycles, repeats, False, udp, log)
        result["loaded"] = scenario(cycles, repeats, True, udp, log)
        result["spin"] = spin_sweep(cycles, spins, log)
    finally:
        seen = watch.stop()
    # other sessions' real-time processes seen during the run, with the seconds each was seen
    result["foreign_rt_seconds"] = dict(sorted(seen.items(), key=lambda kv: -kv[1]))
    result["wall_s"] = round(time.monotonic() - t0, 1)
    result["load_average_1min_end"] = round(os.getloadavg()[0], 2)
    return result


def table(res: dict[str, Any]) -> str:
    lines = [f"wake-up latency [us], median of {res['repeats']} repeats of {res['cycles']} cycles"]
    lines.append(f"{'':22}{'p50':>8}{'p99':>8}{'p99.9':>9}{'max':>9}{'late/1e4':>14}")
    for sc in ("idle", "loaded"):
        d = res[sc]
        for k in ("cyclictest", "sim", "sim_dma", "udp"):
            if k in d:
                f = d[k]
                ov = f"{f.get('overruns_per_1e4', f.get('late_per_1e4', 0.0)):14.2f}"
                lines.append(f"{sc + ' ' + k:22}{f['p50']:8.0f}{f['p99']:8.0f}{f['p99.9']:9.0f}{f['max']:9.0f}{ov}")
            if f"ratio_{k}" in d:
                r = d[f"ratio_{k}"]
                lines.append(f"{'  ratio to cyclictest':22}{r['p50']:8.2f}{r['p99']:8.2f}{r['p99.9']:9.2f}{r['max']:9.2f}")
    lines.append(f"{'spin us':>8}{'cpu %':>8}{'p50':>8}{'p99':>8}{'p99.9':>9}{'max':>9}")
    for r in res["spin"]:
        lines.append(f"{r['spin_us']:8.0f}{r['cpu_per_s'] * 100:8.1f}{r['p50']:8.0f}{r['p99']:8.0f}"
                     f"{r['p99.9']:9.0f}{r['max']:9.0f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=30_000, help="1 ms cycles per run (default 30000 = 30 s)")
    ap.add_argument("--repeats", type=int, default=3, help="back-to-back repeats (medians are quoted)")
    ap.add_argument("--spins", default="0,50,100,200", help="spin settings [us] for the CPU-cost sweep")
    ap.add_argument("--no-udp", action="store_true", help="skip the udp_multicast loop (no netns)")
    ap.add_argument("--quick", action="store_true", help="smoke run: 300 cycles, 1 repeat, spins 0,200")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    if args.quick:
        args.cycles, args.repeats, args.spins = 300, 1, "0,200"
    spins = [float(s) for s in args.spins.split(",") if s.strip()]
    if args.cycles < 100 or args.repeats < 1:
        ap.error("--cycles must be >= 100 and --repeats >= 1")
    res = measure(args.cycles, args.repeats, spins, udp=not args.no_udp,
                  log=lambda s: print(s, file=sys.stderr, flush=True))
    res["command"] = "python benchmarks/loop_latency.py " + " ".join(argv if argv is not None else sys.argv[1:])
    print(table(res))
    args.out.write_text(json.dumps(res, indent=1) + "\n")
    print(f"written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
