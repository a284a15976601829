"""The rig's cost per control cycle, end to end: Rig.read() and Rig.write() on each backend.

A benchmark, not a test (a shared machine gives noisy p99s). benchmarks/hal_cost.py times
the codecs and the raw bus calls; this one times what the control loop actually calls, with
a live emulated DSP at the other end:

- sim: the in-process backend (the DSP's tick, plant included, runs inside read());
- udp_multicast: `pneuservo sim-plant` in another process, both in a private network
  namespace (hal.bench.netns), the loop paced at 1 kHz; placed as in benchmarks/daemon_runs.py,
  the loop on CPU 0 and sim-plant on CPU 1 (a DSP is other hardware: it must not share the
  loop's core), each under SCHED_FIFO with --realtime (sim-plant 10 below the loop);
- the emulated DSP's own tick (what sim-plant spends of its 1 ms).

    python benchmarks/hal_bus_cost.py [-n CYCLES] [--realtime PRIO]
"""

from __future__ import annotations

import argparse
import json
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

from hal.messages import CommandFrame, Valve
from hal.rig import Rig
from hal.sim.dsp import EmulatedDSP
from hal.sim.server import Pacer
from pneuservo.cli.busargs import apply_bus_arguments
from pneuservo.config.loader import load

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))


def stats(name: str, samples: list[int]) -> dict:
    samples.sort()
    return {"name": name, "n": len(samples), "median_us": statistics.median(samples) / 1e3,
            "p99_us": samples[int(0.99 * (len(samples) - 1))] / 1e3}


def rig_cycle(rig: Rig, n: int, label: str, pace: bool) -> list[dict]:
    clock = time.perf_counter_ns
    reads, writes = [], []
    rig.read()
    rig.configure()
    rig.activate()
    pacer = Pacer(0.001) if pace else None
    for k in range(n):
        if pacer is not None:
            pacer.wait()
        t0 = clock()
        rig.read()
        t1 = clock()
        rig.write(3e4 if (k // 500) % 2 == 0 else -3e4)
        t2 = clock()
        reads.append(t1 - t0)
        writes.append(t2 - t1)
    return [stats(f"{label}: Rig.read()", reads), stats(f"{label}: Rig.write(u)", writes)]


def dsp_tick(n: int) -> list[dict]:
    dsp = EmulatedDSP(load(), seed=0)
    clock = time.perf_counter_ns
    ticks = []
    for k in range(n):
        dsp.on_message(CommandFrame(k, 0.5, Valve.A if (k // 500) % 2 == 0 else Valve.B))
        t0 = clock()
        dsp.tick()
        ticks.append(clock() - t0)
    return [stats("EmulatedDSP.tick() (nonlinear plant)", ticks)]


def inside(n: int, group: str, rt: list[str]) -> list[dict]:
    """Runs inside the namespace: the udp_multicast cycle against a sim-plant process."""
    from hal.drivers import open_link
    from hal.sim.server import set_realtime

    args = argparse.Namespace(interface="udp_multicast", channel=group, bitrate=None, serial=None)
    cfg = apply_bus_arguments(load(), args)
    import os

    from daemon_runs import DSP_CPU, LOOP_CPU

    dsp_rt = ["--realtime", str(max(1, int(rt[1]) - 10))] if rt else []
    dsp = subprocess.Popen(["taskset", "-c", str(DSP_CPU), sys.executable, "-m", "pneuservo.cli.main", "sim-plant",
                            "-i", "udp_multicast", "-c", group, *dsp_rt], cwd=REPO, stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL)
    os.sched_setaffinity(0, {LOOP_CPU})
    if rt:
        set_realtime(int(rt[1]))
    try:
        with Rig(open_link(cfg.rig, role="pc"), cfg.rig) as rig:
            t_end = time.monotonic() + 5
            while rig.read().seq < 0 and time.monotonic() < t_end:
                time.sleep(0.001)
            return rig_cycle(rig, n, "udp_multicast", pace=True)
    finally:
        dsp.send_signal(signal.SIGTERM)
        dsp.wait(10)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("-n", type=int, default=5000, help="cycles per measurement")
    p.add_argument("--realtime", type=int, metavar="PRIO", help="SCHED_FIFO for the udp_multicast processes")
    p.add_argument("--inside", metavar="GROUP", help=argparse.SUPPRESS)
    args = p.parse_args()
    rt = ["--realtime", str(args.realtime)] if args.realtime else []
    if args.inside:
        print(json.dumps(inside(args.n, args.inside, rt)))
        return 0
    from hal.bench.netns import NetNs
    from hal.drivers.inproc import open_inproc

    cfg = load()
    with Rig(open_inproc(cfg, seed=0), cfg.rig) as rig:
        rows = rig_cycle(rig, args.n, "sim (in-process, DSP tick inside read)", pace=False)
    rows += dsp_tick(args.n)
    with NetNs() as ns:
        res = ns.run([sys.executable, __file__, "-n", str(args.n), *rt, "--inside", ns.group], cwd=REPO,
                     capture_output=True, text=True, timeout=120)
    if res.returncode != 0:
        print(res.stderr, file=sys.stderr)
        return 1
    rows += json.loads(res.stdout.strip().splitlines()[-1])
    width = max(len(r["name"]) for r in rows)
    print(f"{'':{width}}  median us    p99 us")
    for r in rows:
        print(f"{r['name']:{width}}  {r['median_us']:9.2f} {r['p99_us']:9.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
