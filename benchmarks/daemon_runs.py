"""The daemon's own loop, run as a user runs it, for the benchmarks that read its statistics.

Each run is a fresh process that calls ``pneuservo.daemon.loop.run_loop`` (what `pneuservo
run` calls: the same Loop.run, rig, drive, service and real-time measures), enabled and
tracking a sine, and writes run_loop's final summary (LoopStats.summary() of Loop.run's own
histograms) to a JSON file; the benchmarks never time a copy of the cycle. Paths:
- ``sim``: the in-process simulated rig (its emulated DSP and plant tick inside read());
- ``udp``: udp_multicast against ``pneuservo sim-plant`` (SCHED_FIFO 40 on CPU 1) in a
  private network namespace (hal.bench.netns), so no frame leaves the namespace.
The loop runs at SCHED_FIFO PRIORITY pinned to LOOP_CPU, as cyclictest does in rt_env. On a
rig the DSP is other hardware; here sim-plant is placed like it: on the other core, so it
never takes the loop's CPU (and the loop never delays its 1 kHz tick: on the loop's core,
under the loop's priority, it ran up to ~100 ms late; benchmarks/placement.py).
Each run records where both actually ran (``placement``, from the kernel) and sim-plant's own
timing (``dsp_overruns``, ``dsp_max_late_ms``, ``dsp_watchdog_trips``).

    python benchmarks/daemon_runs.py --child OUT.json [--record R.npy] [pneuservo run options]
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
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(HERE))
from rt_env import LOOP_CPU, PRIORITY

# py-spy on PATH, or beside this interpreter (a venv's bin, not activated)
PY_SPY = shutil.which("py-spy") or shutil.which("py-spy", path=str(Path(sys.executable).parent))

PNEUSERVO = [sys.executable, "-m", "pneuservo.cli.main"]
DSP_CPU = 1
DSP_PRIORITY = 40  # sim-plant: below the loop, above everything SCHED_OTHER
TRAJECTORY = "sine:amplitude=0.05,frequency=1"
KEYS = ("p50", "p99", "p99.9", "max")
STALLS_US = (100, 200, 500, 1000, 2000)  # the stall histogram's edges
SPIN_US = 200.0  # realtime.spin's default: the runs are the daemon as configured


def run_overrides(spin_us: float, controller: str | None, phase_cpu: bool = False) -> list[str]:
    sets = [f"realtime.priority={PRIORITY}", f"realtime.cpus=[{LOOP_CPU}]", f"realtime.spin={spin_us * 1e-6:g}",
            "safety.overrun_max=100000"]  # a burst of host stalls must not stop the measurement
    if controller:
        sets.append(f"controller.kind={controller}")
    if phase_cpu:
        sets.append("realtime.phase_cpu=true")
    return sets


def child(argv: list[str]) -> int:
    """In the run's own process: run_loop with the overrides, its summary to ``--child``."""
    from pneuservo.cli.busargs import add_bus_arguments, apply_bus_arguments
    from pneuservo.config.loader import load
    from pneuservo.daemon.commands import jsonable
    from pneuservo.daemon.loop import run_loop

    ap = argparse.ArgumentParser()
    ap.add_argument("--child", type=Path, required=True)
    ap.add_argument("--duration", type=float, required=True)
    ap.add_argument("--socket", required=True)
    ap.add_argument("--record")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    add_bus_arguments(ap)
    args = ap.parse_args(argv)
    cfg = apply_bus_arguments(load(None, tuple(args.overrides)), args)
    summary: dict = {}
    code = run_loop(cfg, duration=args.duration, socket=args.socket, enable=True, trajectory=TRAJECTORY,
                    record=args.record, overrides=tuple(args.overrides), summary=summary)
    summary["placement"] = sched_of(os.getpid())  # as run_loop's real-time measures left this process
    summary["prefetch"] = cfg.realtime.prefetch if cfg.rig.backend != "sim" else 0.0  # the rig's share of the spin
    args.child.write_text(json.dumps(jsonable(summary)))
    return code


def _child_argv(out: Path, d: str, cycles: int, spin_us: float, controller: str | None,
                phase_cpu: bool = False) -> list[str]:
    argv = [sys.executable, str(Path(__file__).resolve()), "--child", str(out), "--duration", f"{cycles / 1000:g}",
            "--socket", f"{d}/s.sock", "--record", "run.npy", "--set", f"telemetry.directory={d}"]
    for s in run_overrides(spin_us, controller, phase_cpu):
        argv += ["--set", s]
    return argv


def run(path: str, cycles: int, spin_us: float = SPIN_US, controller: str | None = None,
        profile: Path | None = None, phase_cpu: bool = False, dsp_cpu: int = DSP_CPU,
        sets: tuple[str, ...] = ()) -> dict[str, Any]:
    """One run of the loop on ``path`` ('sim' or 'udp'): its figures (see ``figures``).
    ``profile``: run it under py-spy (1 kHz sampling, raw stacks written there); ``phase_cpu``:
    with realtime.phase_cpu, so the figures also hold each phase's thread CPU time; ``dsp_cpu``:
    the CPU sim-plant is pinned to (LOOP_CPU only to measure what sharing costs); ``sets``: more
    config overrides (KEY=VALUE, as `pneuservo run --set`), for an A/B of a setting. A run that
    fails to start (on a busy machine the service may not report in time) is tried once more."""
    try:
        return _run(path, cycles, spin_us, controller, profile, phase_cpu, dsp_cpu, sets)
    except RuntimeError as exc:
        print(f"daemon_runs: {path} run failed, trying once more: {str(exc)[-300:]}", file=sys.stderr, flush=True)
        f = _run(path, cycles, spin_us, controller, profile, phase_cpu, dsp_cpu, sets)
        f["retried"] = True
        return f


def _run(path: str, cycles: int, spin_us: float, controller: str | None, profile: Path | None,
         phase_cpu: bool = False, dsp_cpu: int = DSP_CPU, sets: tuple[str, ...] = ()) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "summary.json"
        argv = _child_argv(out, d, cycles, spin_us, controller, phase_cpu)
        for s in sets:
            argv += ["--set", s]
        if profile is not None:
            argv = [PY_SPY or "py-spy", "record", "--format", "raw", "-o", str(profile), "-r", "1000",
                    "--nonblocking", "--"] + argv
        timeout = cycles / 1000 + 120
        extra: dict[str, Any] = {}
        if path == "sim":
            res = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=timeout, check=False)
        else:
            res, extra = _run_udp(argv, d, timeout, dsp_cpu)
        if res.returncode != 0 or not out.exists():
            raise RuntimeError(f"the loop ({path}) failed (exit {res.returncode}): {res.stderr.strip()[-800:]}")
        summary = json.loads(out.read_text())
        f = figures(summary, cycles, np.load(Path(d) / "run.npy"))
    f["placement"] = {"loop": summary["placement"]}
    if "dsp_placement" in extra:
        f["placement"]["sim-plant"] = extra.pop("dsp_placement")
    f.update(extra, path=path, spin_us=spin_us, controller=controller or "configured")
    f["frames"], f["lost"] = summary["rig"]["frames"], summary["rig"]["lost"]
    f["prefetch"] = summary.get("prefetch", 0.0)
    return f


def _run_udp(argv: list[str], d: str, timeout: float, dsp_cpu: int) -> tuple[subprocess.CompletedProcess, dict]:
    from hal.bench.netns import NetNs

    with NetNs() as ns:
        err = Path(d) / "sim-plant.err"
        with open(err, "w") as f:  # a file, not a pipe: nobody reads it while the loop runs
            dsp = ns.popen(["taskset", "-c", str(dsp_cpu)] + PNEUSERVO +
                           ["sim-plant", "-i", "udp_multicast", "-c", ns.group, "--realtime", str(DSP_PRIORITY)],
                           cwd=REPO, stdout=subprocess.PIPE, stderr=f, text=True)
        t_end = time.monotonic() + 60
        while "serving" not in err.read_text():  # "sim-plant: serving on ..." once its bus is open
            if dsp.poll() is not None or time.monotonic() > t_end:
                raise RuntimeError(f"sim-plant did not start: {err.read_text()[-500:]}")
            time.sleep(0.05)
        dsp_sched = sched_of(dsp.pid)  # nsenter and taskset exec: this pid is sim-plant itself
        res = ns.run(argv + ["-i", "udp_multicast", "-c", ns.group], cwd=REPO, capture_output=True, text=True,
                     timeout=timeout)
        dsp.send_signal(signal.SIGTERM)
        dsp_out, _ = dsp.communicate(timeout=20)
    extra: dict[str, Any] = {"dsp_placement": dsp_sched}
    for line in reversed(dsp_out.strip().splitlines()):
        if line.startswith("{"):  # the emulator's own timing: its 1 kHz tick and its watchdog
            s = json.loads(line)
            extra.update(dsp_watchdog_trips=s.get("watchdog_trips"), dsp_overruns=s.get("overruns"),
                         dsp_max_late_ms=s.get("max_late_ms"))
            break
    return res, extra


def sched_of(pid: int) -> dict[str, Any]:
    """Where a process runs, as the kernel has it: its CPUs and its scheduling class and priority."""
    policy = os.sched_getscheduler(pid)
    name = {os.SCHED_FIFO: "SCHED_FIFO", os.SCHED_RR: "SCHED_RR", os.SCHED_OTHER: "SCHED_OTHER"}.get(policy, str(policy))
    return {"cpus": sorted(os.sched_getaffinity(pid)), "policy": name, "priority": os.sched_getparam(pid).sched_priority}


def placement_text(pl: dict[str, Any]) -> str:
    """'loop CPU 0 SCHED_FIFO 50, sim-plant CPU 1 SCHED_FIFO 40' from a run's ``placement``."""
    def one(d: dict) -> str:
        return f"CPU {','.join(map(str, d['cpus']))} {d['policy']} {d['priority']}"
    return ", ".join(f"{name} {one(d)}" for name, d in pl.items())


def us(h: dict) -> dict[str, float]:
    """p50/p99/p99.9/max of a LoopStats histogram summary, in us."""
    return {k: round(h[k] * 1e6, 1) for k in KEYS}


def figures(summary: dict, cycles_asked: int, rec: np.ndarray) -> dict[str, Any]:
    """The loop's own figures, in us: LoopStats' latencies (sleep return before the spin, wake
    after it, deadline to command written) and phases; from the run's telemetry the compute
    from read to write per cycle, the overruns classified and the wake-latency stall counts."""
    loop = summary["loop"]
    n = loop["cycles"]
    out: dict[str, Any] = {"cycles": n, "sleep": us(loop["sleep_latency"]), "wake": us(loop["wake_latency"]),
                           "write": us(loop["write_latency"]), "no_sleep": loop.get("no_sleep", 0)}
    out["overruns"], out["missed"] = loop["overruns"], loop["missed"]
    out["overruns_per_1e4"] = 1e4 * loop["overruns"] / max(n, 1)
    out["cpu_per_s"] = summary["cpu"]
    out["phases"] = {k: us(v) for k, v in loop["phases"].items()}
    out["cycle"] = us(loop["cycle"])
    if "loop_cpu" in summary:  # realtime.phase_cpu: the same phases in thread CPU time
        out["phases_cpu"] = {k: us(v) for k, v in summary["loop_cpu"]["phases"].items()}
        out["cycle_cpu"] = us(summary["loop_cpu"]["cycle"])
    out["final_state"] = summary.get("state")
    work = (rec["t_read"] + rec["t_control"] + rec["t_write"]) * 1e6
    out["compute"] = {k: round(float(np.percentile(work, q, method="inverted_cdf")), 1)
                      for k, q in (("p50", 50), ("p99", 99), ("p99.9", 99.9))} | {"max": round(float(work.max()), 1)}
    lat = rec["wake_latency"] * 1e6
    out["wake_beyond_us_per_1e4"] = {str(e): round(1e4 * float((lat > e).sum()) / max(lat.size, 1), 2)
                                     for e in STALLS_US}
    out["overrun_kinds"] = classify_overruns(rec)
    if n < 0.9 * cycles_asked:
        out["warning"] = f"only {n} of {cycles_asked} cycles ran"
    return out


def classify_overruns(a: np.ndarray) -> dict[str, Any]:
    """Each overrun is a wake more than a period late (the process did not run: a stall or a
    preemption while it slept or spun), or a cycle that started late because the previous
    one's work ran past the deadline (or was preempted during it)."""
    idx = np.flatnonzero(np.diff(a["overruns"], prepend=0.0) > 0)
    late = a["wake_latency"][idx] > 1e-3
    work = a["t_read"] + a["t_control"] + a["t_write"]
    before = idx[~late] - 1
    prev = work[before[before >= 0]]
    return {"late_wake": int(late.sum()), "in_cycle": int((~late).sum()),
            "prev_work_max_us": round(float(prev.max() * 1e6), 1) if prev.size else 0.0}


if __name__ == "__main__":
    sys.exit(child(sys.argv[1:]))
