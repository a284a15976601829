"""Run every benchmark of issue 5 and write benchmarks/REPORT.md and benchmarks/report.json.

    python -m benchmarks.run_all            # the default: about 6 minutes on this 2-core VM
    python -m benchmarks.run_all --full     # 30 000 cycles per latency run: about 15 minutes
    python -m benchmarks.run_all --quick    # smoke run of every script (seconds; figures meaningless)

(``python benchmarks/run_all.py`` is the same.) In order, each as its own process so that
none inherits another's scheduling or heap:
1. benchmarks/loop_latency.py: the loop against cyclictest, idle and loaded, and the spin sweep;
2. benchmarks/cycle_cost.py: per-phase cost of a cycle (paced at 1 kHz) and the py-spy profile;
3. benchmarks/sim_throughput.py: scalar and batch simulation throughput, against solve_ivp.
Each writes its JSON next to this file (or in --out-dir); this script merges them into
report.json (the issue's keys at the top level, every figure below them) and renders REPORT.md
with the machine, the date, the figures, the ratios and each target reached or missed.
A script that is missing or fails is reported as such and its keys are null; the others still run.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(HERE))  # the sibling scripts, run as `-m benchmarks.run_all` or as a file
from rt_env import machine

KEYS = ("loop_p99_us", "cyclictest_p99_us", "loop_p999_us", "cyclictest_p999_us", "overruns_per_1e4_loaded",
        "cycle_compute_p99_us", "batch_1000x2s_wall_s", "single_nonlinear_realtime_factor")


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


def top_level(lat: dict | None, cost: dict | None, sim: dict | None) -> dict[str, Any]:
    r: dict[str, Any] = {k: None for k in KEYS}
    if lat:
        idle, loaded = lat["idle"], lat["loaded"]
        r["loop_p99_us"], r["loop_p999_us"] = idle["sim"]["p99"], idle["sim"]["p99.9"]
        r["cyclictest_p99_us"], r["cyclictest_p999_us"] = idle["cyclictest"]["p99"], idle["cyclictest"]["p99.9"]
        r["loop_p99_over_cyclictest"] = idle["ratio_sim"]["p99"]
        r["loop_p999_over_cyclictest"] = idle["ratio_sim"]["p99.9"]
        loops = [k for k in ("sim", "udp") if k in loaded]
        r["overruns_per_1e4_loaded"] = max(loaded[k]["overruns_per_1e4"] for k in loops)  # the worse path
        r["cyclictest_late_per_1e4_loaded"] = loaded["cyclictest"]["late_per_1e4"]
        for k in loops:
            r[f"overruns_per_1e4_loaded_{k}"] = loaded[k]["overruns_per_1e4"]
        if "sim_dma" in idle:  # the loop with /dev/cpu_dma_latency held at 0, as cyclictest runs
            r["loop_dma_p99_us"], r["loop_dma_p999_us"] = idle["sim_dma"]["p99"], idle["sim_dma"]["p99.9"]
            r["loop_dma_p99_over_cyclictest"] = idle["ratio_sim_dma"]["p99"]
            r["loop_dma_p999_over_cyclictest"] = idle["ratio_sim_dma"]["p99.9"]
        if "sim_dma" in loaded:
            r["overruns_per_1e4_loaded_sim_dma"] = loaded["sim_dma"]["overruns_per_1e4"]
        if "udp" in idle:
            r["loop_udp_p99_us"], r["loop_udp_p999_us"] = idle["udp"]["p99"], idle["udp"]["p99.9"]
            r["loop_udp_p99_over_cyclictest"] = idle["ratio_udp"]["p99"]
            r["loop_udp_p999_over_cyclictest"] = idle["ratio_udp"]["p99.9"]
        r["loop_p99_us_loaded"], r["cyclictest_p99_us_loaded"] = loaded["sim"]["p99"], loaded["cyclictest"]["p99"]
        r["loop_p999_us_loaded"] = loaded["sim"]["p99.9"]
        r["cyclictest_p999_us_loaded"] = loaded["cyclictest"]["p99.9"]
        r["spin_cpu_per_s"] = {f"{s['spin_us']:g}us": s["cpu_per_s"] for s in lat["spin"]}
    if cost:
        r["cycle_compute_p99_us"] = cost["cycle_compute_p99_us"]
    if sim:
        r["batch_1000x2s_wall_s"] = sim.get("batch_1000x2s_wall_s")
        r["single_nonlinear_realtime_factor"] = sim.get("single_nonlinear_realtime_factor")
    return r


def targets(r: dict[str, Any]) -> list[dict[str, Any]]:
    """The issue's targets: (what, measured, limit, reached)."""
    def row(what: str, value: Any, limit: str, ok: bool | None) -> dict[str, Any]:
        return {"target": what, "measured": value, "limit": limit,
                "status": "not measured" if ok is None else ("reached" if ok else "missed")}

    def get(k: str) -> Any:
        return r.get(k)

    rows = []
    ratio = get("loop_p99_over_cyclictest")
    rows.append(row("loop p99 wake latency <= cyclictest p99 (same run)",
                    None if ratio is None else f"{get('loop_p99_us'):.0f} vs {get('cyclictest_p99_us'):.0f} us "
                                               f"(ratio {ratio:.2f})", "ratio <= 1", None if ratio is None else ratio <= 1))
    ratio = get("loop_p999_over_cyclictest")
    rows.append(row("loop p99.9 <= 2 x cyclictest p99.9",
                    None if ratio is None else f"{get('loop_p999_us'):.0f} vs {get('cyclictest_p999_us'):.0f} us "
                                               f"(ratio {ratio:.2f})", "ratio <= 2", None if ratio is None else ratio <= 2))
    v = get("overruns_per_1e4_loaded")
    rows.append(row("overruns, other core loaded", None if v is None else f"{v:.2f} per 1e4 cycles "
                    f"(cyclictest late > 1 ms: {get('cyclictest_late_per_1e4_loaded'):.2f})", "<= 1 per 1e4",
                    None if v is None else v <= 1))
    v = get("cycle_compute_p99_us")
    rows.append(row("full cycle compute (read to write) p99", None if v is None else f"{v:.0f} us", "<= 150 us",
                    None if v is None else v <= 150))
    v = get("batch_1000x2s_wall_s")
    rows.append(row("batch of 1000 nonlinear closed loops, 2 s each", None if v is None else f"{v:.1f} s",
                    "<= 60 s", None if v is None else v <= 60))
    v = get("single_nonlinear_realtime_factor")
    rows.append(row("single nonlinear closed loop, real-time factor", None if v is None else f"{v:.1f}",
                    ">= 10", None if v is None else v >= 10))
    return rows


# -- REPORT.md --------------------------------------------------------------------------

def _f(v: Any, fmt: str = ".0f") -> str:
    return "n/a" if v is None else format(v, fmt)


def _lat_table(sc: dict) -> list[str]:
    lines = ["| | p50 | p99 | p99.9 | max | overruns / 1e4 | late > 1 ms / 1e4 |", "|---|--:|--:|--:|--:|--:|--:|"]
    names = {"cyclictest": "cyclictest", "sim": "loop, in-process sim",
             "sim_dma": "loop, in-process sim, /dev/cpu_dma_latency = 0 held", "udp": "loop, udp_multicast + sim-plant"}
    for k, label in names.items():
        if k not in sc:
            continue
        f = sc[k]
        lines.append(f"| {label} | {f['p50']:.0f} | {f['p99']:.0f} | {f['p99.9']:.0f} | {f['max']:.0f} | "
                     f"{_f(f.get('overruns_per_1e4'), '.2f')} | {_f(f.get('late_per_1e4'), '.2f')} |")
        if f"ratio_{k}" in sc:
            r = sc[f"ratio_{k}"]
            lines.append(f"| &nbsp;&nbsp;ratio to cyclictest | {r['p50']:.2f} | {r['p99']:.2f} | {r['p99.9']:.2f} | "
                         f"{r['max']:.2f} | | |")
    return lines


def _latency(lat: dict) -> list[str]:
    m = lat["machine"]
    out = ["## 1. Wake-up latency: the loop against cyclictest",
           "",
           (f"Median of {lat['repeats']} back-to-back repeats of {lat['cycles']} cycles each (1 ms period), "
           f"SCHED_FIFO {lat['priority']}, pinned to CPU {lat['loop_cpu']}; ratios are the median of the per-repeat "
           "ratios against the cyclictest run of the same repeat. Wake latency = wake - deadline, us; "
           "percentiles are the upper edges of 1 us bins for both. The loop's figures are its own LoopStats "
           "(the summary `pneuservo run` prints). Load average at the start "
           f"{m.get('load_average_1min')}, at the end {lat.get('load_average_1min_end')}."),
           "", "Idle (the rest of the machine as it is):", ""]
    out += _lat_table(lat["idle"])
    out += ["", f"Loaded: a bounded hog (busy loop + 32 MiB copies) pinned to CPU {lat['hog_cpu']}:", ""]
    out += _lat_table(lat["loaded"])
    out += ["", ("The loop's own compute per phase in those runs (LoopStats, p99 in us, median over the repeats; on "
            "the in-process sim `read` includes the emulated plant):"), "",
            "| run | read | control | write | telemetry | commands | housekeeping | whole cycle |",
            "|---|--:|--:|--:|--:|--:|--:|--:|"]
    for sc in ("idle", "loaded"):
        for k in ("sim", "sim_dma", "udp"):
            runs = lat[sc]["runs"].get(k) or []
            if runs:
                med = {ph: statistics.median(r["compute_p99_us"][ph] for r in runs) for ph in runs[0]["compute_p99_us"]}
                whole = statistics.median(r["cycle_p99_us"] for r in runs)
                out.append(f"| {sc} {k} | " + " | ".join(f"{med.get(ph, 0):.0f}" for ph in
                           ("read", "control", "write", "telemetry", "commands", "housekeeping")) + f" | {whole:.0f} |")
    out += ["", ("What the spin tail costs (in-process sim, idle): CPU time of the loop process per wall second "
            "(getrusage), and the latency it buys:"), "",
            "| spin [us] | CPU [% of a core] | p50 | p99 | p99.9 | max | overruns / 1e4 |",
            "|--:|--:|--:|--:|--:|--:|--:|"]
    for r in lat["spin"]:
        out.append(f"| {r['spin_us']:.0f} | {100 * r['cpu_per_s']:.1f} | {r['p50']:.0f} | {r['p99']:.0f} | "
                   f"{r['p99.9']:.0f} | {r['max']:.0f} | {r['overruns_per_1e4']:.2f} |")
    sp = {r["spin_us"]: r for r in lat["spin"]}
    if 0 in sp and 200 in sp:
        out += ["", (f"The default 200 us spin costs {100 * (sp[200]['cpu_per_s'] - sp[0]['cpu_per_s']):.1f} % of a "
                "core over no spin; the rest of the CPU time is the cycle's work (plant included on the "
                "in-process sim).")]
    return out


def _cost(cost: dict) -> list[str]:
    pacing = "paced at 1 kHz by the loop Timer under SCHED_FIFO 50 on CPU 0" if cost["paced"] else "as fast as possible"
    out = ["## 2. Cost of one cycle", "",
           (f"Median of {cost.get('repeats', 1)} repeats of {cost['cycles']} cycles per controller, {pacing}, "
           f"gc frozen; median / p99 in us against a budget of {cost['budget_us']:.0f} us. "
           "inproc: the in-process sim (its emulated DSP and plant tick inside read(), shown as `plant` and "
           "taken out of `read (HAL only)` and `full cycle`); can: Rig on a python-can virtual bus with the "
           "real CanCodec (E2E checked), emulated DSP outside the timed span. `full cycle` = read start to "
           "write end. The virtual bus deep-copies every frame it sends, part of `write` on can."), ""]
    for path, kinds in cost["paths"].items():
        out += [f"**{path}**", "", "| phase | " + " | ".join(kinds) + " |", "|---|" + "--:|" * len(kinds)]
        first = next(iter(kinds.values()))
        for name, v in first.items():
            if isinstance(v, dict):
                out.append(f"| {name} | " + " | ".join(f"{r[name]['median_us']:.1f} / {r[name]['p99_us']:.1f}"
                                                       for r in kinds.values()) + " |")
        out.append("")
    fast = cost.get("unpaced_full_cycle") or {}
    if fast:
        out += ["The same cycles unpaced (back to back right after, warm caches), `full cycle` median / p99:", "",
                "| path | " + " | ".join(next(iter(fast.values()))) + " |", "|---|" + "--:|" * len(next(iter(fast.values())))]
        out += [f"| {path} | " + " | ".join(f"{f['median_us']:.1f} / {f['p99_us']:.1f}" for f in kinds.values()) + " |"
                for path, kinds in fast.items()]
        out.append("")
    prof = cost.get("profile") or {}
    if "own" in prof:
        out += [(f"Profile (py-spy at 1 kHz sampling of `pneuservo run` on the in-process sim, SCHED_FIFO 50: "
                f"{prof['samples']} samples in the cycle's work, {prof.get('waiting_samples', 0)} more in Timer.wait "
                f"(sleep and spin) left out; the emulated plant is {prof['plant_pct']} % of the work):"), "",
                "| own % | function | | inclusive % | function |", "|--:|---|---|--:|---|"]
        for a, b in zip(prof["own"][:12], prof["inclusive"][:12]):
            out.append(f"| {a['pct']} | `{a['function']}` | | {b['pct']} | `{b['function']}` |")
    elif prof:
        out.append(f"Profile: {prof.get('error')}")
    return out


def _sim(sim: dict) -> list[str]:
    out = ["## 3. Simulation throughput (benchmarks/sim_throughput.py)", "",
           (f"batch_1000x2s_wall_s = {_f(sim.get('batch_1000x2s_wall_s'), '.2f')} s, "
           f"single_nonlinear_realtime_factor = {_f(sim.get('single_nonlinear_realtime_factor'), '.2f')}."), ""]
    rows = [("scalar", p, 1, s) for p, s in (sim.get("scalar") or {}).items()]
    rows += [("batch", b["plant"], b["N"], b) for b in sim.get("batch") or []]
    if rows:
        out += ["| mode | plant | N | wall s | sim s / wall s | x separate runs |", "|---|---|--:|--:|--:|--:|"]
        for mode, plant, n, r in rows:
            out.append(f"| {mode} | {plant} | {n} | {_f(r.get('wall_s'), '.3f')} | {_f(r.get('sim_s_per_wall_s'), '.1f')} | "
                       f"{_f(r.get('speedup_vs_separate', 1.0 if mode == 'scalar' else None), '.2f')} |")
    ivp = sim.get("solve_ivp") or {}
    ch = ivp.get("solve_ivp_chosen")
    if ch:
        out += ["", (f"solve_ivp ({ch.get('method')}, rtol {ch.get('rtol')}) on the same closed loop: "
                f"{_f(ivp.get('solve_ivp_over_rk4_same_loop_wall'), '.1f')} x the wall time of pneuservo's RK4 in the "
                f"same loop; stacked for N = {ivp.get('batch_N')}: {_f(ivp.get('solve_ivp_stacked_over_batch_wall'), '.1f')} "
                "x the batch.")]
    for key in ("profile_single_nonlinear_2s", "profile_batch_nonlinear_0.2s"):
        if sim.get(key):
            out += ["", f"{key} (cProfile, top own time):", "", "```"] + sim[key].get("top_tottime", [])[:6] + ["```"]
    return out


def render(rep: dict) -> str:
    m = rep["machine"]
    out = ["# pneuservo benchmarks (issue 5)", "",
           f"Generated by `{rep['command'].strip()}` on {rep['date']} in {rep['wall_s']:.0f} s.", "",
           (f"Machine: {m['cpu']}, {m['cores']} cores ({m['virtualisation']}), Linux {m['kernel']}, Python {m['python']}. "
           f"Load average (1, 5, 15 min) {m['load_average_start']} at the start, {m['load_average_end']} at the end."), "",
           ("This is a shared 2-core VM: other work ran during the measurement, and the hypervisor stalls "
           "its vCPUs for up to milliseconds (cyclictest sees those too). Absolute tails are pessimistic "
           "and vary from run to run; the ratios against cyclictest in the same repeat are the figures "
           "to compare."), "", "## Targets", "", "| target | measured | limit | status |", "|---|---|---|---|"]
    out += [f"| {t['target']} | {t['measured'] or 'n/a'} | {t['limit']} | {t['status']} |" for t in rep["targets"]]
    for name, why in rep.get("problems", {}).items():
        out += ["", f"**{name}: {why}.**"]
    if rep.get("notes"):
        out += ["", "Notes:", ""] + [f"- {n}" for n in rep["notes"]]
    for key, fn in (("loop_latency", _latency), ("cycle_cost", _cost), ("sim_throughput", _sim)):
        if rep.get(key):
            out += [""] + fn(rep[key])
    out += ["", "Raw figures: report.json (the issue's keys at the top level, every run below them).", ""]
    return "\n".join(out)


def _spread(runs: list[dict], key: str) -> str:
    v = [r[key] for r in runs]
    return f"{min(v):.0f}-{max(v):.0f}" if v else "n/a"


def notes(rep: dict) -> list[str]:
    """For each missed target, the figures that bound it (from this run's data)."""
    out: list[str] = []
    st = {t["target"]: t["status"] for t in rep["targets"]}
    lat, cost = rep.get("loop_latency"), rep.get("cycle_cost")
    missed = [k for k, v in st.items() if v == "missed"]
    if lat and any("wake latency" in k or "p99.9" in k for k in missed):
        runs = lat["idle"]["runs"]
        out.append("Latency tail: over the idle repeats the loop's p99 ranged "
                   f"{_spread(runs['sim'], 'p99')} us and cyclictest's {_spread(runs['cyclictest'], 'p99')} us; "
                   f"p99.9 {_spread(runs['sim'], 'p99.9')} against {_spread(runs['cyclictest'], 'p99.9')} us; maxima "
                   f"{_spread(runs['sim'], 'max')} against {_spread(runs['cyclictest'], 'max')} us. With "
                   f"{lat['cycles']} cycles p99.9 is set by the worst {max(1, lat['cycles'] // 1000)} wakes: one "
                   "host stall moves it. The loop spins its last "
                   "200 us, so its p50 is 1 us, but a stall that lands in the sleep or the spin shows in full, "
                   "as it does for cyclictest.")
    if lat and st.get("overruns, other core loaded") == "missed":
        ld = lat["loaded"]
        wk = [r for k in ("sim", "udp") for r in ld["runs"].get(k, [])]
        kinds = [r["overrun_kinds"] for r in wk if "overrun_kinds" in r]
        late, inc = sum(k["late_wake"] for k in kinds), sum(k["in_cycle"] for k in kinds)
        work = max((k["prev_work_max_us"] for k in kinds), default=0.0)
        med = max(r["compute_p99_us"]["read"] + r["compute_p99_us"]["control"] + r["compute_p99_us"]["write"]
                  for r in wk) if wk else 0.0
        out.append(f"Overruns (loaded, all loop runs, from the telemetry): {late} woke more than 1 ms late, {inc} "
                   "started late because the cycle before ran past its deadline (its read+control+write "
                   f"reached {work:.0f} us, while the sum of the phases' p99s is at most {med:.0f} us: a cycle "
                   "preempted or stalled mid-work). cyclictest woke more than 1 ms late "
                   f"{ld['cyclictest']['late_per_1e4']:.2f} times per 1e4 in the same repeats (loop: "
                   f"{rep['overruns_per_1e4_loaded']:.2f}).")
    if lat and "sim_dma" in lat["idle"] and "sim_dma" in lat["loaded"]:
        i, ld = lat["idle"], lat["loaded"]
        out.append("cyclictest holds /dev/cpu_dma_latency at 0 while it runs (this guest's cpuidle: "
                   f"{lat.get('cpuidle', 'unknown')}); the daemon makes the same request itself "
                   "(realtime.cpu_dma_latency, default 0). With a second request held from outside as a check "
                   f"(median of the repeats, idle -> loaded): p99 {i['sim_dma']['p99']:.0f} / {ld['sim_dma']['p99']:.0f} "
                   f"us (as deployed {i['sim']['p99']:.0f} / {ld['sim']['p99']:.0f}), p99.9 {i['sim_dma']['p99.9']:.0f} / "
                   f"{ld['sim_dma']['p99.9']:.0f} us (as deployed {i['sim']['p99.9']:.0f} / {ld['sim']['p99.9']:.0f}), "
                   f"overruns per 1e4 {i['sim_dma']['overruns_per_1e4']:.1f} / {ld['sim_dma']['overruns_per_1e4']:.1f} "
                   f"(as deployed {i['sim']['overruns_per_1e4']:.1f} / {ld['sim']['overruns_per_1e4']:.1f}).")
    if lat and lat.get("foreign_rt_seconds"):
        top = sorted(lat["foreign_rt_seconds"].items(), key=lambda kv: -kv[1])[:4]
        out.append(f"Other real-time processes ran during the latency runs (priority, command: seconds seen, of "
                   f"{lat['wall_s']:.0f} s): " + "; ".join(f"`{k}`: {v}" for k, v in top) +
                   f". Those above priority {lat['priority']} preempt both the loop and cyclictest on their CPU.")
    if cost and st.get("full cycle compute (read to write) p99") == "missed":
        kind = cost["controller"]
        f = cost["paths"]["can"][kind]["full cycle"] if "can" in cost["paths"] else None
        prof = (cost.get("profile") or {}).get("own", [])
        top = ", ".join(f"{e['function'].split(' ')[0]} {e['pct']} %" for e in prof[:4])
        fast = (cost.get("unpaced_full_cycle") or {}).get("can", {}).get(kind)
        if f:
            cmp = (f" The same cycles unpaced, back to back: median {fast['median_us']:.0f}, p99 "
                   f"{fast['p99_us']:.0f} us: the paced cycle pays for what the sleep costs it (caches and "
                   "branch predictors refilled, CPU woken, preemption by others' work)." if fast else "")
            ph = cost["paths"]["can"][kind]
            parts = ", ".join(f"{n} {ph[n]['median_us']:.0f} / {ph[n]['p99_us']:.0f}" for n in
                              ("read", "decode", "step", "estimator", "controller", "safety", "write", "encode"))
            out.append(f"Cycle compute ({kind}, can path, paced at 1 kHz): median {f['median_us']:.0f} us, p99 "
                       f"{f['p99_us']:.0f}, p99.9 {f['p999_us']:.0f}, max {f['max_us']:.0f} us.{cmp} Phases, "
                       f"median / p99 us: {parts} (step holds estimator, reference, controller and safety; write "
                       f"holds encode and python-can's virtual send). Top own time in the 1 kHz profile: {top}.")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smoke-run every script (figures meaningless)")
    ap.add_argument("--full", action="store_true", help="30 000 cycles per latency run, 5 sim repeats")
    ap.add_argument("--cycles", type=int, help="cycles per latency run (default 5000; --full 30000)")
    ap.add_argument("--repeats", type=int, default=3, help="repeats of each latency pair and sim figure")
    ap.add_argument("--no-udp", action="store_true", help="skip the udp_multicast loop (no netns)")
    ap.add_argument("--reuse", action="store_true",
                    help="run nothing: render the report from the JSONs already in --out-dir")
    ap.add_argument("--out-dir", type=Path, default=HERE, help="where the JSONs, REPORT.md and report.json go")
    args = ap.parse_args(argv)
    log = lambda s: print(s, file=sys.stderr, flush=True)
    out = args.out_dir
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    info = machine()
    date = datetime.now(UTC).isoformat(timespec="seconds")
    cycles = args.cycles or (30_000 if args.full else 5000)
    lat_args = ["--quick"] if args.quick else ["--cycles", str(cycles), "--repeats", str(args.repeats)]
    if args.no_udp:
        lat_args.append("--no-udp")
    cost_args = ["--quick"] if args.quick else []
    sim_args = ["--quick"] if args.quick else ["--repeats", str(5 if args.full else args.repeats)]
    problems: dict[str, str] = {}
    lat, problems["loop_latency"] = run_script("loop_latency", lat_args, out / "loop_latency.json", log, args.reuse)
    cost, problems["cycle_cost"] = run_script("cycle_cost", cost_args, out / "cycle_cost.json", log, args.reuse)
    sim, problems["sim_throughput"] = run_script("sim_throughput", sim_args, out / "sim_throughput.json", log,
                                                 args.reuse)
    problems = {k: v for k, v in problems.items() if v}
    info["load_average_end"] = [round(x, 2) for x in os.getloadavg()]
    report: dict[str, Any] = top_level(lat, cost, sim)
    report["targets"] = targets(report)
    report["notes"] = notes({**report, "loop_latency": lat, "cycle_cost": cost})
    report.update(machine=info, date=date, wall_s=round(time.monotonic() - t0, 1), problems=problems,
                  command="python -m benchmarks.run_all " + " ".join(argv if argv is not None else sys.argv[1:]))
    report.update(loop_latency=lat, cycle_cost=cost, sim_throughput=sim)
    (out / "report.json").write_text(json.dumps(report, indent=1) + "\n")
    (out / "REPORT.md").write_text(render(report))
    for p in problems.values():
        log(f"run_all: {p}")
    log(f"run_all: wrote {out / 'REPORT.md'} and {out / 'report.json'} in {report['wall_s']:.0f} s")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
