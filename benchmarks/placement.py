"""Where the emulated DSP runs: sim-plant on the other core against on the loop's own core.

A benchmark, not a test. On a rig the DSP is other hardware; on this bench sim-plant is a
process on the same 2 cores as the loop. Every benchmark runs it on the other core (CPU 1,
SCHED_FIFO 40; benchmarks/daemon_runs.py): this measures why, alternately in the same run,
with the daemon's loop on the bus path (mdsc, CPU 0, SCHED_FIFO 50) and sim-plant on CPU 1
or on CPU 0 under the loop's priority: the loop's LoopStats (cycle, read, deadline-to-write)
and sim-plant's own 1 kHz timing (its latest period, its watchdog trips). Each run's
placement is read back from the kernel.

    python benchmarks/placement.py                   # 2 runs of each, 8000 cycles: ~1 min
    python benchmarks/placement.py --repeats 4 --cycles 30000

Results: a line per run, the ratios (loop's core / other core, medians over the repeats)
and benchmarks/placement.json.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import daemon_runs
from rt_env import LOOP_CPU, finish, provenance

OUT = Path(__file__).with_name("placement.json")
PLACES = {"other core": daemon_runs.DSP_CPU, "loop's core": LOOP_CPU}


def measure(cycles: int, repeats: int, log=print) -> dict[str, Any]:
    rows: dict[str, list] = {label: [] for label in PLACES}
    for r in range(repeats):  # alternating, and the order swapped every repeat
        for label in (list(PLACES) if r % 2 == 0 else list(PLACES)[::-1]):
            f = daemon_runs.run("udp", cycles, controller="mdsc", dsp_cpu=PLACES[label])
            row = {"placement": daemon_runs.placement_text(f["placement"]), "cycle": f["cycle"], "write": f["write"],
                   "read": f["phases"]["read"], "overruns": f["overruns"], "dsp_overruns": f.get("dsp_overruns"),
                   "dsp_max_late_ms": f.get("dsp_max_late_ms"), "dsp_watchdog_trips": f.get("dsp_watchdog_trips")}
            rows[label].append(row)
            log(f"{label}: {row['placement']}: cycle p50/p99 {f['cycle']['p50']:.0f}/{f['cycle']['p99']:.0f} us, "
                f"read p99 {row['read']['p99']:.0f}, write latency p50/p99 {f['write']['p50']:.0f}/"
                f"{f['write']['p99']:.0f} us, loop overruns {f['overruns']}; sim-plant late at most "
                f"{row['dsp_max_late_ms']} ms, watchdog trips {row['dsp_watchdog_trips']}")
    med = lambda label, k, q: float(np.median([x[k][q] for x in rows[label]]))
    ratio = {f"{k} {q}": round(med("loop's core", k, q) / med("other core", k, q), 3)
             for k in ("cycle", "read", "write") for q in ("p50", "p99")}
    late = {label: float(np.median([x["dsp_max_late_ms"] for x in rows[label]])) for label in PLACES}
    log("loop's core / other core, medians over the repeats: " + ", ".join(f"{k} {v:.2f}" for k, v in ratio.items())
        + "; sim-plant's latest period (median): " + ", ".join(f"{k} {v:.1f} ms" for k, v in late.items()))
    return {"runs": rows, "ratio_same_over_other": ratio, "dsp_max_late_ms_median": late}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=8000, help="1 ms cycles per run")
    ap.add_argument("--repeats", type=int, default=2, help="runs of each placement")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    if args.cycles < 100 or args.repeats < 1:
        ap.error("--cycles must be >= 100 and --repeats >= 1")
    meta = provenance("benchmarks/placement.py", argv)
    res = {**finish(meta), "cycles": args.cycles, "repeats": args.repeats,
           **measure(args.cycles, args.repeats, log=lambda s: print(s, flush=True))}
    args.out.write_text(json.dumps(res, indent=1) + "\n")
    print(f"written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
