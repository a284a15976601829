"""What a `profile:file=` trajectory costs the loop as it arrives: the loop's side of the
command pipe (LoopEnd.poll_commands, once a period) while the service writes the command.

A benchmark, not a test: it measures this machine. For each size, a 0.5 Hz, 20 mm sine
sampled at 1 kHz is written as a CSV, built into the command as the service builds it
(make_command), and sent through a real pair of channels (pneuservo.daemon.ipc) by a writer
thread, the loop side polling every 1 ms. Figures, medians of the repeats: the dearest poll
(what one cycle pays), the sum over the polls, and the polls it took. The reference, in the
same run: pickle.loads of the same spline in the form the loop got before (a list of
tuples), which it paid in one cycle (60k rows: 35 cycles without control in the daemon).

    python benchmarks/profile_cost.py [--rows 20000,60000,100000] [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import math
import pickle
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from rt_env import finish, provenance  # noqa: E402

from pneuservo.config.loader import load
from pneuservo.daemon import ipc
from pneuservo.daemon.commands import make_command
from pneuservo.trajectory import clamped_spline

OUT = Path(__file__).resolve().parent / "profile_cost.json"


def write_profile(path: Path, rows: int) -> tuple[list[float], list[float]]:
    ts = [k * 1e-3 for k in range(rows)]
    xs = [0.02 * math.sin(math.pi * t) for t in ts]  # 0.5 Hz
    path.write_text("".join(f"{t:.6f},{x:.6f}\n" for t, x in zip(ts, xs)))
    return ts, xs


def one_arrival(cfg, cmd) -> dict:
    loop_end, service_end = ipc.make_channels(cfg)
    try:
        def writer() -> None:
            service_end.send_command(1, cmd)
            while service_end.pending:
                service_end.flush()
                time.sleep(2e-4)

        th = threading.Thread(target=writer)
        th.start()
        costs, got, deadline = [], False, time.monotonic() + 10
        while not got and time.monotonic() < deadline:
            t0 = time.perf_counter()
            got = bool(loop_end.poll_commands())
            costs.append(time.perf_counter() - t0)
            time.sleep(1e-3)
        th.join()
        if not got:
            raise RuntimeError("the command did not arrive within 10 s")
        return {"max_ms": max(costs) * 1e3, "sum_ms": sum(costs) * 1e3, "polls": len(costs)}
    finally:
        loop_end.close()
        service_end.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rows", default="20000,60000,100000")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--out", default=str(OUT))
    args = p.parse_args(argv)
    meta = provenance("benchmarks/profile_cost.py", argv)
    cfg = load()
    results = []
    with tempfile.TemporaryDirectory() as d:
        for rows in (int(r) for r in args.rows.split(",")):
            path = Path(d) / f"p{rows}.csv"
            ts, xs = write_profile(path, rows)
            cmd = make_command("trajectory", {"spec": f"profile:file={path}"}, cfg)
            runs = [one_arrival(cfg, cmd) for _ in range(args.repeats)]
            old = pickle.dumps(clamped_spline(ts, [x - xs[0] for x in xs]), protocol=pickle.HIGHEST_PROTOCOL)
            ref = []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                pickle.loads(old)  # noqa: S301 - our own pickle
                ref.append((time.perf_counter() - t0) * 1e3)
            res = {"rows": rows, "bytes": len(pickle.dumps(cmd, protocol=pickle.HIGHEST_PROTOCOL)),
                   **{k: round(statistics.median(r[k] for r in runs), 2) for k in ("max_ms", "sum_ms", "polls")},
                   "lists_loads_ms": round(statistics.median(ref), 2)}
            res["ratio_lists_over_max"] = round(res["lists_loads_ms"] / res["max_ms"], 1)
            results.append(res)
            print(f"{rows:>7} rows, {res['bytes'] / 1e6:.1f} MB: dearest poll {res['max_ms']:.2f} ms, "
                  f"{res['polls']:.0f} polls, {res['sum_ms']:.2f} ms in all; the lists' loads alone "
                  f"{res['lists_loads_ms']:.2f} ms ({res['ratio_lists_over_max']}x)", flush=True)
    Path(args.out).write_text(json.dumps({**finish(meta), "results": results}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
