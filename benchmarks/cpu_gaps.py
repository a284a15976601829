"""What the machine takes from a running real-time thread: the gaps a busy loop sees.

A benchmark, not a test: it measures this machine.

    python benchmarks/cpu_gaps.py                         # CPU 0 and 1, SCHED_FIFO 50 and 99, 5 s each
    python benchmarks/cpu_gaps.py --cpus 0 --priorities 50 --seconds 20

cyclictest measures how late a sleeping thread wakes; a loop cycle is a running thread, and
what stretches a cycle's p99 is the time taken from it while it runs. Here one process,
pinned to a CPU at SCHED_FIFO, reads CLOCK_MONOTONIC (time.perf_counter_ns) in a tight
loop for the given time; a step between two reads longer than 10 us is a gap (the
loop's own iteration is well under 1 us). For each gap the thread's CPU time
(time.thread_time_ns) over it says who had the time: charged to the thread, it is
interrupt or softirq work run in its context (this kernel has no IRQ_TIME_ACCOUNTING) or
host time the guest did not see as steal; not charged, the thread was off the CPU
(preempted by a higher priority, or the vCPU descheduled and reported as steal).

Per (CPU, priority): gaps per second longer than 20, 50, 100, 200 and 500 us, the share of
milliseconds that hold a gap over 100 us, the median gap over 50 us and the median share
of it charged to the thread. The whole JSON with its provenance: --out (default: none).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from rt_env import finish, provenance

EDGES_US = (20, 50, 100, 200, 500)
GAP_NS = 10_000


def probe(cpu: int, priority: int, seconds: float) -> dict:
    """In this process: pin, SCHED_FIFO, spin; the gaps' figures."""
    import numpy as np

    os.sched_setaffinity(0, {cpu})
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    now, cpu_ns = time.perf_counter_ns, time.thread_time_ns
    walls = np.zeros(200_000, dtype=np.int64)
    cpus = np.zeros(200_000, dtype=np.int64)
    n = 0
    end = now() + int(seconds * 1e9)
    last, last_cpu = now(), cpu_ns()
    while True:
        t = now()
        if t - last > GAP_NS and n < walls.size:
            walls[n], cpus[n] = t - last, cpu_ns() - last_cpu
            n += 1
        if t > end:
            break
        last, last_cpu = t, cpu_ns()
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    w, c = walls[:n] / 1e3, cpus[:n] / 1e3
    big = w > 50
    return {"cpu": cpu, "priority": priority, "seconds": seconds, "gaps": int(n),
            "per_s_over_us": {str(e): round(float((w > e).sum()) / seconds, 1) for e in EDGES_US},
            "ms_with_gap_over_100us_pct": round(100 * float((w > 100).sum()) / (seconds * 1000), 2),
            "median_gap_over_50us_us": round(float(np.median(w[big])), 1) if big.any() else 0.0,
            "median_share_charged": round(float(np.median(c[big] / w[big])), 2) if big.any() else 0.0}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cpus", default="0,1")
    ap.add_argument("--priorities", default="50,99")
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--probe", nargs=3, type=float, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.probe:
        print(json.dumps(probe(int(args.probe[0]), int(args.probe[1]), args.probe[2])))
        return 0
    meta = provenance("benchmarks/cpu_gaps.py", argv)
    rows = []
    for prio in (int(p) for p in args.priorities.split(",")):
        for cpu in (int(c) for c in args.cpus.split(",")):
            res = subprocess.run([sys.executable, __file__, "--probe", str(cpu), str(prio), str(args.seconds)],
                                 capture_output=True, text=True, timeout=args.seconds + 60, check=True)
            row = json.loads(res.stdout)
            rows.append(row)
            print(f"CPU {cpu} SCHED_FIFO {prio}: gaps/s over 20/50/100/200/500 us "
                  + "/".join(f"{v:g}" for v in row["per_s_over_us"].values())
                  + f"; {row['ms_with_gap_over_100us_pct']} % of ms hold one over 100 us; median gap over 50 us "
                  f"{row['median_gap_over_50us_us']} us, {row['median_share_charged']:.0%} of it charged to the thread",
                  flush=True)
    if args.out:
        args.out.write_text(json.dumps({**finish(meta), "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
