"""The cost of one control cycle, phase by phase, median and p99 in us, against 1000 us.

A benchmark, not a test: it measures this machine (shared and noisy: p99s are pessimistic).

    python benchmarks/cycle_cost.py                  # paced at 1 kHz, 3 x 3000 cycles per controller and path
    python benchmarks/cycle_cost.py --fast           # as fast as possible (warm caches: optimistic)
    python benchmarks/cycle_cost.py --quick          # smoke run: 200 cycles, fast, no profile

The daemon's own objects, wired as pneuservo.daemon.loop wires them (open_rig, Drive, the
shared-memory telemetry Ring), run the loop's read -> drive.step -> write -> telemetry push
on two paths:
- inproc: the in-process simulated rig (rig.backend 'sim'); its read() steps the emulated
  DSP and its nonlinear plant, which a real rig does not: that tick is timed on its own and
  taken out of "read (HAL only)" and of the full cycle;
- can: the real protocol on a python-can 'virtual' bus: Rig.read() polls the bus and runs
  CanCodec (E2E counter and CRC checked) on each frame, Rig.write() encodes and sends a
  CommandFrame; the emulated DSP at the other end is stepped outside the timed span.
Each of pid, dsc, mdsc and ffopid drives in turn (a bumpless switch, a 50 mm 1 Hz sine).
Inside the cycle the estimator, the controller, the supervisor (check, clamp and slew) and
the codec are timed by wrapping the instances' methods (about 0.1 us each, included).
Paced runs use the loop's own Timer (absolute deadlines, sleep-then-spin) under SCHED_FIFO
50 on CPU 0 with the gc frozen, as `pneuservo run` does; so the caches are as cold as the
loop's. "full cycle" is read start to write end (the emulated plant excluded), the figure the
issue's 150 us target is about; report.json's cycle_compute_p99_us is that of the can path
with the configured controller.

Paced runs are followed by the same cycles unpaced (back to back, warm caches) for comparison.
--profile also samples `pneuservo run` at 1 kHz with py-spy and lists the top functions of the
cycle by own and inclusive time (the samples in Timer.wait, sleep and spin, set apart).

Results: a table on stdout and benchmarks/cycle_cost.json.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from array import array
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parent.parent
OUT = Path(__file__).with_name("cycle_cost.json")
BUDGET_US = 1000.0
TARGET_US = 150.0
KINDS = ("pid", "dsc", "mdsc", "ffopid")
TRAJECTORY = "sine:amplitude=0.05,frequency=1"
MID_STROKE = 0.15  # m: where each measurement's sine starts
# the slots timed inside a cycle (plant: the in-process DSP's tick; decode/encode: CanCodec)
INNER = ("plant", "estimator", "controller", "safety", "decode", "encode")
OUTER = ("read", "step", "write", "telemetry")


class Instrument:
    """Wraps bound methods so that each call adds its time [ns] to ``acc[slot]``."""

    def __init__(self) -> None:
        self.acc = [0] * len(INNER)
        self.wrapped: list[tuple[object, str]] = []

    def wrap(self, obj: object, attr: str, slot: str) -> None:
        f = getattr(obj, attr)
        acc, i, clock = self.acc, INNER.index(slot), time.perf_counter_ns

        def timed(*a: Any, **kw: Any) -> Any:
            t0 = clock()
            try:
                return f(*a, **kw)
            finally:
                acc[i] += clock() - t0

        setattr(obj, attr, timed)
        self.wrapped.append((obj, attr))

    def clear(self) -> None:
        for i in range(len(self.acc)):
            self.acc[i] = 0

    def unwrap(self) -> None:
        for obj, attr in self.wrapped:
            delattr(obj, attr)  # the class's method shows through again
        self.wrapped.clear()


def _cfg(path: str):
    from pneuservo.config.loader import load

    cfg = load()
    if path == "can":
        rig = cfg.rig
        can = dataclasses.replace(rig.can, interface="virtual", channel=f"cycle-cost-{os.getpid()}")
        cfg = dataclasses.replace(cfg, rig=dataclasses.replace(rig, backend="can", can=can))
    return cfg


class Bench:
    """One path's rig, drive and ring, and the cycle with its timings."""

    def __init__(self, path: str) -> None:
        from hal.drivers.can_link import CanLink
        from hal.rig import Rig
        from hal.sim.dsp import EmulatedDSP
        from pneuservo.daemon.drive import Drive
        from pneuservo.daemon.loop import open_rig
        from pneuservo.daemon.telemetry import Ring

        self.path = path
        self.cfg = cfg = _cfg(path)
        self.dt = cfg.loop.period
        self.inst = Instrument()
        self.dsp_link = None
        if path == "inproc":
            self.rig = open_rig(cfg)
            self.dsp = self.rig.link.dsp
            self.inst.wrap(self.dsp, "tick", "plant")
        else:
            self.dsp = EmulatedDSP(cfg, seed=cfg.simulator.seed)
            self.dsp_link = CanLink(cfg.rig.can, "dsp")
            self.rig = Rig(CanLink(cfg.rig.can, "pc"), cfg.rig)
            self.rig.configure()
            self.rig.activate()
            self.inst.wrap(self.rig.link.codec, "receive", "decode")
            self.inst.wrap(self.rig.link.codec, "encode", "encode")
        self.drive = Drive(cfg, self.dt, rig=self.rig)
        self.ring = Ring.create(cfg.telemetry.ring_capacity)
        self.inst.wrap(self.drive.estimator, "update", "estimator")
        for c in self.drive.controllers.values():
            self.inst.wrap(c, "update", "controller")
        self.inst.wrap(self.drive.supervisor, "check", "safety")
        self.inst.wrap(self.drive.supervisor, "clamp_and_slew", "safety")
        self.t = 0.0

    def dsp_in(self) -> None:
        if self.dsp_link is not None:
            for m in self.dsp.tick():
                self.dsp_link.send(m)

    def dsp_out(self) -> None:
        if self.dsp_link is not None:
            for m in self.dsp_link.poll():
                self.dsp.on_message(m)

    def start(self, kind: str) -> None:
        from pneuservo.daemon.commands import make_command

        d = self.drive
        for name in ("disable", "reset-fault"):  # each measurement starts afresh, from rest
            d.command(self.t, make_command(name))
        for _ in range(20):  # frames in, the drive out of INIT, the piston settled
            self.cycle()
        d.command(self.t, make_command("controller", {"kind": kind}))
        d.command(self.t, make_command("enable"))
        d.command(self.t, make_command("move", {"position": MID_STROKE}))  # disabled, it drifted
        for _ in range(5000):
            self.cycle()
            if d.out.motion_done:
                break
        d.command(self.t, make_command("trajectory", {"spec": TRAJECTORY}))

    def cycle(self) -> tuple[int, ...]:
        """One cycle as pneuservo.daemon.loop.Loop.run does it; the outer phases' times [ns]."""
        clock = time.perf_counter_ns
        rig, drive = self.rig, self.drive
        self.dsp_in()
        self.inst.clear()
        self.t += self.dt
        c0 = clock()
        s = rig.read()
        c1 = clock()
        out = drive.step(self.t, s, 0)
        c2 = clock()
        if out.active:
            rig.write(out.u)
        else:
            rig.safe()
        c3 = clock()
        self.ring.push(self.t, out.x_ref, s.x, out.x1, out.x2, out.x3, out.u, 0.0, 0.0, s.p1, s.p2,
                       float(out.state is out.state.ENABLED), float(out.fault), 0.0, (c1 - c0) * 1e-9,
                       (c2 - c1) * 1e-9, (c3 - c2) * 1e-9, 0.0, out.th1, out.th2, out.th3, out.d0, out.beta,
                       out.D, float(out.valve_switchings))
        c4 = clock()
        self.dsp_out()
        return c1 - c0, c2 - c1, c3 - c2, c4 - c3

    def close(self) -> None:
        self.inst.unwrap()
        self.rig.close()
        if self.dsp_link is not None:
            self.dsp_link.close()
        self.ring.close()
        self.ring.unlink()


def run_kind(bench: Bench, kind: str, cycles: int, wait: Callable[[], object] | None) -> dict[str, Any]:
    bench.start(kind)
    cols = {name: array("q", bytes(8 * cycles)) for name in OUTER + INNER}
    outer = [cols[n] for n in OUTER]
    inner = [cols[n] for n in INNER]
    acc = bench.inst.acc
    for k in range(cycles):
        if wait is not None:
            wait()
        times = bench.cycle()
        for col, v in zip(outer, times):
            col[k] = v
        for col, v in zip(inner, acc):
            col[k] = v
    if bench.drive.state.value != "enabled":
        raise RuntimeError(f"{bench.path}/{kind}: the drive left 'enabled' ({bench.drive.state.value}, "
                           f"fault {bench.drive.out.fault}): the figures would not be a tracking cycle")
    a = {n: np.frombuffer(c, dtype=np.int64).astype(float) / 1e3 for n, c in cols.items()}
    a["full cycle"] = a["read"] - a["plant"] + a["step"] + a["write"]
    if a["plant"].any():  # the in-process sim: show what its read is without the emulated plant
        a["read (HAL only)"] = a["read"] - a["plant"]
        a["full cycle + plant"] = a["read"] + a["step"] + a["write"]
    rows: dict[str, dict[str, float]] = {}
    for name, v in a.items():
        if not v.any():
            continue  # a slot this path does not have (plant on can, codec on inproc)
        rows[name] = {"median_us": round(float(np.median(v)), 2), "p99_us": round(float(np.percentile(v, 99)), 2),
                      "p999_us": round(float(np.percentile(v, 99.9)), 2), "max_us": round(float(v.max()), 2)}
    return rows


def combine(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Per phase, the median over repeated runs of each statistic (the largest max)."""
    out: dict[str, Any] = {}
    for name, first in runs[0].items():
        if isinstance(first, dict):
            out[name] = {k: round((max if k == "max_us" else statistics.median)(r[name][k] for r in runs), 2)
                         for k in first}
        else:
            out[name] = sum(r[name] for r in runs)  # overruns
    return out


def measure(cycles: int, paced: bool, repeats: int = 1, paths: tuple[str, ...] = ("inproc", "can"),
            log=print) -> dict[str, Any]:
    """Each path; per repeat, each controller in turn (so a burst of host noise spreads over
    all of them), ``cycles`` paced cycles and, if paced, the same again unpaced."""
    from pneuservo.daemon import rt
    from pneuservo.daemon.timer import RealTime, Timer

    measures = []
    cpus = os.sched_getaffinity(0)
    if paced:
        measures = rt.apply(rt.RealtimeConfig(priority=50, cpus=(0,)))
    measures.append(rt.set_gc("freeze"))
    result: dict[str, Any] = {"cycles": cycles, "repeats": repeats, "paced": paced, "budget_us": BUDGET_US,
                              "measures": [m.as_dict() for m in measures], "paths": {}}
    try:
        for path in paths:
            bench = Bench(path)
            try:
                runs: dict[str, list] = {k: [] for k in KINDS}
                fast: dict[str, list] = {k: [] for k in KINDS}
                for _ in range(repeats):
                    for kind in KINDS:
                        timer = Timer(bench.dt, RealTime(2e-4)) if paced else None
                        rows = run_kind(bench, kind, cycles, timer.wait if timer else None)
                        if timer is not None:
                            rows["overruns"] = timer.overruns
                            # the same cycles back to back: warm caches, no sleep in between
                            fast[kind].append({"full cycle": run_kind(bench, kind, cycles, None)["full cycle"]})
                        runs[kind].append(rows)
                res = {kind: combine(r) for kind, r in runs.items()}
                for kind, rows in res.items():
                    f = rows["full cycle"]
                    log(f"{path} {kind}: full cycle median {f['median_us']:.1f} us, p99 {f['p99_us']:.1f} us")
                result["paths"][path] = res
                if paced:
                    result.setdefault("unpaced_full_cycle", {})[path] = {
                        k: combine(v)["full cycle"] for k, v in fast.items()}
            finally:
                bench.close()
    finally:
        rt.restore_gc()
        if paced:  # what a child (py-spy, the profiled loop) would otherwise inherit
            os.sched_setaffinity(0, cpus)
            try:
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
            except OSError:
                pass
    from pneuservo.config.loader import load

    kind = load().controller.kind
    result["controller"] = kind
    main_path = result["paths"].get("can") or result["paths"]["inproc"]
    result["cycle_compute_p99_us"] = main_path[kind]["full cycle"]["p99_us"]
    return result


# -- the profile ------------------------------------------------------------------------

def profile(seconds: float = 20.0, rate: int = 1000) -> dict[str, Any]:
    """py-spy on `pneuservo run` at 1 kHz (SCHED_FIFO 50, CPU 0, as loop_latency runs it);
    the top functions of the cycle by own and inclusive samples, Timer.wait (sleep and spin)
    set apart."""
    exe = shutil.which("py-spy")
    if exe is None:
        return {"error": "py-spy not installed (pip install py-spy)"}
    with tempfile.TemporaryDirectory() as d:
        raw = Path(d) / "profile.txt"
        argv = [exe, "record", "--format", "raw", "-o", str(raw), "-r", str(rate), "--nonblocking", "--",
                sys.executable, "-m", "pneuservo.cli.main", "run", "--duration", f"{seconds:g}",
                "--trajectory", TRAJECTORY, "--socket", str(Path(d) / "s.sock"),
                "--set", "realtime.priority=50", "--set", "realtime.cpus=[0]"]
        res = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=300, check=False)
        if res.returncode != 0 or not raw.exists():
            return {"error": f"py-spy failed: {res.stderr.strip()[-400:]}"}
        text = raw.read_text()
    return summarise_profile(text)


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
    lines = [(f"cycle cost [us], median of {res['repeats']} x {res['cycles']} cycles per controller, "
             f"{'paced at 1 kHz' if res['paced'] else 'as fast as possible'}; budget {BUDGET_US:.0f} us")]
    for path, kinds in res["paths"].items():
        lines.append(f"{path:28}" + "".join(f"{k:>16}" for k in kinds))
        names = list(next(iter(kinds.values())))
        for name in names:
            if not isinstance(next(iter(kinds.values()))[name], dict):
                continue
            cells = "".join(f"{r[name]['median_us']:7.1f} /{r[name]['p99_us']:7.1f}" for r in kinds.values())
            lines.append(f"  {name:26}{cells}")
    lines.append("(median / p99)")
    prof = res.get("profile")
    if prof and "own" in prof:
        lines.append(f"profile: {prof['samples']} samples in Loop.run, emulated plant {prof['plant_pct']} %")
        for e in prof["own"][:10]:
            lines.append(f"  {e['pct']:5.1f} %  {e['function']}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=3000, help="cycles per controller, path and repeat")
    ap.add_argument("--repeats", type=int, default=3, help="repeats (medians of each statistic are quoted)")
    ap.add_argument("--fast", action="store_true", help="do not pace at 1 kHz (no SCHED_FIFO either)")
    ap.add_argument("--no-profile", action="store_true", help="skip the py-spy profile")
    ap.add_argument("--profile-seconds", type=float, default=20.0, help="seconds of the loop profiled")
    ap.add_argument("--quick", action="store_true", help="smoke run: 200 cycles, fast, no profile")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    if args.quick:
        args.cycles, args.fast, args.no_profile, args.repeats = 200, True, True, 1
    if args.cycles < 100:
        ap.error("--cycles must be >= 100")
    if args.repeats < 1:
        ap.error("--repeats must be >= 1")
    res = measure(args.cycles, paced=not args.fast, repeats=args.repeats, log=lambda s: print(s, file=sys.stderr, flush=True))
    if not args.no_profile:
        res["profile"] = profile(args.profile_seconds)
    res["command"] = "python benchmarks/cycle_cost.py " + " ".join(argv if argv is not None else sys.argv[1:])
    print(table(res))
    args.out.write_text(json.dumps(res, indent=1) + "\n")
    print(f"written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
