"""Run every benchmark and write benchmarks/REPORT.md and benchmarks/report.json.

    python -m benchmarks.run_all            # every benchmark file, then the report: about 11 minutes
    python -m benchmarks.run_all --quick    # smoke run of every script (figures meaningless)
    python -m benchmarks.run_all --reuse    # no measurement: re-render from the JSONs already here

(``python benchmarks/run_all.py`` is the same.) In order, each as its own process so that
none inherits another's scheduling or heap, each writing its JSON next to this file (or in
--out-dir), each JSON with its own date, commit, command line, machine and load average at
its start and end:
1. loop_latency.py: the daemon loop's sleep, wake and write latency against cyclictest,
   idle and loaded, overruns against cyclictest beyond the loop's slack, the spin sweep;
2. cycle_cost.py: each controller's cycle, phase by phase, on the bus path and the
   in-process sim, from the loop's own statistics, and the py-spy profiles;
3. sim_throughput.py: scalar, batch and N separate runs, against solve_ivp;
4. hal_cost.py: the HAL's codecs and bus calls;
5. view_latency.py: the loop with the live view open and closed.
report.json: the issue's keys at the top level, the targets, notes made from the data,
then each script's whole JSON; REPORT.md renders it. A script that is missing or fails is
named in the report and its keys are null. ``--reuse`` keeps every JSON's own provenance and
says in both files that it was rendered from earlier measurements.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(HERE))  # the sibling scripts, run as `-m benchmarks.run_all` or as a file
from report import notes, render, targets, top_level
from rt_env import commit, machine

# name: (arguments of the default run, of --quick)
SCRIPTS: dict[str, tuple[list[str], list[str]]] = {
    "loop_latency": (["--cycles", "30000", "--repeats", "1", "--spin-cycles", "5000"], ["--quick"]),
    "cycle_cost": (["--cycles", "5000", "--profile-cycles", "8000"], ["--quick"]),
    "sim_throughput": (["--repeats", "3"], ["--quick"]),
    "hal_cost": (["-n", "5000"], ["-n", "500"]),
    "view_latency": (["--seconds", "10", "--repeats", "1"], ["--quick"]),
}


def run_script(name: str, args: list[str], out: Path, log, reuse: bool = False) -> tuple[dict | None, str]:
    """Run benchmarks/<name>.py with ``--out out``; (its JSON, '' or why there is none).
    ``reuse``: run nothing, read ``out`` as a previous run left it."""
    if reuse:
        if not out.exists():
            return None, f"{out.name} is not there to reuse: its figures are missing from this report"
        try:
            return json.loads(out.read_text()), ""
        except ValueError as exc:
            return None, f"{out.name} is not readable JSON: {exc}"
    script = HERE / f"{name}.py"
    if not script.exists():
        return None, f"benchmarks/{name}.py is not there (yet): its figures are missing from this report"
    argv = [sys.executable, str(script), *args, "--out", str(out)]
    log(f"run_all: {' '.join(argv[1:])}")
    t0 = time.monotonic()
    res = subprocess.run(argv, cwd=REPO, stdout=subprocess.PIPE, stderr=None, text=True, check=False)
    log(f"run_all: {name} took {time.monotonic() - t0:.0f} s")
    if res.returncode != 0:
        return None, f"benchmarks/{name}.py failed (exit {res.returncode}); see its output"
    try:
        return json.loads(out.read_text()), ""
    except (OSError, ValueError) as exc:
        return None, f"benchmarks/{name}.py wrote no readable {out.name}: {exc}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smoke-run every script (figures meaningless)")
    ap.add_argument("--reuse", action="store_true",
                    help="run nothing: render the report from the JSONs already in --out-dir")
    ap.add_argument("--only", help="comma-separated scripts to run (the others are reused from --out-dir)")
    ap.add_argument("--out-dir", type=Path, default=HERE, help="where the JSONs, REPORT.md and report.json go")
    args = ap.parse_args(argv)
    log = lambda s: print(s, file=sys.stderr, flush=True)
    out = args.out_dir
    out.mkdir(parents=True, exist_ok=True)
    only = set(args.only.split(",")) if args.only else None
    if only and not only <= set(SCRIPTS):
        ap.error(f"--only: unknown script(s) {', '.join(sorted(only - set(SCRIPTS)))}")
    t0 = time.monotonic()
    info = machine()
    rendered = {"date": datetime.now(UTC).isoformat(timespec="seconds"), "commit": commit(),
                "command": "python -m benchmarks.run_all " + " ".join(argv if argv is not None else sys.argv[1:]),
                "reuse": args.reuse, "machine": info}
    data: dict[str, dict | None] = {}
    problems: dict[str, str] = {}
    for name, (default, quick) in SCRIPTS.items():
        reuse = args.reuse or (only is not None and name not in only)
        data[name], why = run_script(name, quick if args.quick else default, out / f"{name}.json", log, reuse)
        if why:
            problems[name] = why
    rendered["machine"] = {**info, "load_average_end": [round(x, 2) for x in os.getloadavg()]}
    rendered["wall_s"] = round(time.monotonic() - t0, 1)
    report: dict[str, Any] = top_level(data)
    report["targets"] = targets(report)
    report["notes"] = notes(report, data)
    report["rendered"] = rendered
    report["problems"] = problems
    report.update(data)
    (out / "report.json").write_text(json.dumps(report, indent=1) + "\n")
    (out / "REPORT.md").write_text(render(report))
    for p in problems.values():
        log(f"run_all: {p}")
    log(f"run_all: wrote {out / 'REPORT.md'} and {out / 'report.json'} in {rendered['wall_s']:.0f} s")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
