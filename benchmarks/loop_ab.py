"""An interleaved A/B of the daemon's own loop: this tree against another commit, same run.

A benchmark, not a test: on a shared machine only figures taken side by side compare.

    python benchmarks/loop_ab.py --base main~3                        # bus path, every controller
    python benchmarks/loop_ab.py --base HEAD~1 --paths sim --kinds mdsc --repeats 5 --cycles 10000

The base commit is checked out in a temporary git worktree; each repeat runs every
(path, controller) once on the base and once on this tree, in alternating order, through
benchmarks/daemon_runs.py (the loop as a user runs it: run_loop at SCHED_FIFO on CPU 0,
enabled, tracking a sine), with PYTHONPATH naming the tree whose loop runs (sim-plant is
this tree's in both). The figures are Loop.run's LoopStats of each run; per (path,
controller) the table gives the median over repeats of each run's p50 and p99 of the whole
cycle, of each phase and of the wake and deadline-to-write latencies, base and new, and their ratio new / base. Results: stdout and
--out (default: none).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(HERE))
import daemon_runs
from rt_env import finish, provenance

LATENCIES = {"wake_latency": "wake", "write_latency": "write"}  # Loop.run's, from the deadline
FIGURES = ("cycle", "read", "control", "write", "telemetry", "commands", "housekeeping", *LATENCIES)


def _figure(f: dict[str, Any], name: str, q: str) -> float:
    if name in LATENCIES:
        return f[LATENCIES[name]][q]
    return f["cycle"][q] if name == "cycle" else f["phases"][name][q]


def run(base: str, paths: list[str], kinds: list[str], repeats: int, cycles: int, log) -> dict[str, Any]:
    rev = subprocess.run(["git", "-C", str(REPO), "rev-parse", base], capture_output=True, text=True, check=True)
    base_sha = rev.stdout.strip()
    runs: dict[str, dict[str, list]] = {}
    old = os.environ.get("PYTHONPATH")
    with tempfile.TemporaryDirectory() as d:
        tree = Path(d) / "base"
        subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(tree), base_sha],
                       capture_output=True, text=True, check=True)
        trees = {"base": str(tree), "new": str(REPO)}
        try:
            for r in range(repeats):
                for path in paths:
                    for kind in kinds:
                        order = ("base", "new") if r % 2 == 0 else ("new", "base")
                        for side in order:
                            os.environ["PYTHONPATH"] = trees[side]
                            f = daemon_runs.run(path, cycles, controller=kind)
                            runs.setdefault(f"{path} {kind}", {}).setdefault(side, []).append(f)
                            log(f"repeat {r} {path} {kind} {side}: cycle p50/p99 {f['cycle']['p50']:.0f}/"
                                f"{f['cycle']['p99']:.0f} us")
        finally:
            if old is None:
                os.environ.pop("PYTHONPATH", None)
            else:
                os.environ["PYTHONPATH"] = old
            subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(tree)],
                           capture_output=True, check=False)
    table: dict[str, Any] = {}
    for key, sides in runs.items():
        row = table[key] = {}
        for name in FIGURES:
            for q in ("p50", "p99"):
                b = statistics.median(_figure(f, name, q) for f in sides["base"])
                n = statistics.median(_figure(f, name, q) for f in sides["new"])
                row[f"{name}_{q}"] = {"base": b, "new": n, "ratio": round(n / b, 3) if b else None}
    return {"base": base, "base_commit": base_sha, "repeats": repeats, "cycles": cycles, "table": table}


def render(res: dict[str, Any]) -> str:
    lines = [f"base {res['base']} ({res['base_commit'][:10]}) against this tree: medians over {res['repeats']} "
             f"interleaved repeats of {res['cycles']} cycles, us (new / base)"]
    for key, row in res["table"].items():
        cells = [f"{name} {row[f'{name}_p50']['base']:.0f}->{row[f'{name}_p50']['new']:.0f}"
                 f"/{row[f'{name}_p99']['base']:.0f}->{row[f'{name}_p99']['new']:.0f}"
                 f" ({row[f'{name}_p50']['ratio']}, {row[f'{name}_p99']['ratio']})" for name in FIGURES]
        lines.append(f"{key}: p50/p99 " + "; ".join(cells))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", required=True, help="the commit to compare against (any git revision)")
    ap.add_argument("--paths", default="udp", help="comma-separated: udp, sim (default udp)")
    ap.add_argument("--kinds", default="pid,dsc,mdsc,ffopid", help="comma-separated controllers")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--cycles", type=int, default=5000)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    meta = provenance("benchmarks/loop_ab.py", argv)
    res = run(args.base, args.paths.split(","), args.kinds.split(","), args.repeats, args.cycles,
              lambda s: print(s, file=sys.stderr, flush=True))
    res = {**finish(meta), **res}
    print(render(res))
    if args.out:
        args.out.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
