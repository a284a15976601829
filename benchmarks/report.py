"""report.json's top-level keys, the targets, the notes (made from the data) and REPORT.md,
from the benchmark JSONs (benchmarks/run_all.py calls these)."""

from __future__ import annotations

from typing import Any

from daemon_runs import placement_text

KEYS = ("loop_sleep_p99_us", "loop_sleep_p999_us", "loop_write_latency_p99_us", "loop_write_latency_p999_us",
        "cyclictest_p99_us", "cyclictest_p999_us", "cycle_whole_p99_us", "housekeeping_p99_us",
        "overruns_per_1e4_loaded", "cyclictest_beyond_slack_per_1e4_loaded", "commit", "date",
        "loop_p99_us", "loop_p999_us", "cycle_compute_p99_us", "batch_1000x2s_wall_s",
        "single_nonlinear_realtime_factor")
QUIET_LOAD = 1.0  # 1-min load average at a script's start above which its figures are 'loaded'
LAT = ("sleep", "wake", "write")
LAT_LABEL = {"sleep": "sleep return (before the spin)", "wake": "wake (after the spin)",
             "write": "deadline to command written"}
PATH_LABEL = {"sim": "in-process sim", "udp": "udp_multicast + sim-plant"}


def _bus(lat: dict) -> str:
    return "udp" if "udp" in lat["paths"] else lat["paths"][0]


def provenance(data: dict[str, dict | None]) -> dict[str, dict]:
    return {name: {"date": j.get("date"), "commit": j.get("commit"), "command": j.get("command"),
                   "wall_s": j.get("wall_s"), "load_average_start": j.get("machine", {}).get("load_average_start"),
                   "load_average_end": j.get("machine", {}).get("load_average_end")}
            for name, j in data.items() if j}


def top_level(data: dict[str, dict | None]) -> dict[str, Any]:
    lat, cost, sim = data.get("loop_latency"), data.get("cycle_cost"), data.get("sim_throughput")
    r: dict[str, Any] = {k: None for k in KEYS}
    r["measured"] = provenance(data)
    loads = [(p["load_average_start"] or [0])[0] for p in r["measured"].values() if p["date"]]
    unknown = [k for k, p in r["measured"].items() if not p["date"]]
    r["machine_state"] = ("loaded" if loads and max(loads) > QUIET_LOAD else
                          "unknown (JSONs without provenance)" if unknown or not loads else "quiet")
    first = lat or cost or sim
    if first:
        r["date"], r["commit"] = first.get("date"), first.get("commit")
    if lat:
        path = r["loop_path"] = _bus(lat)
        for sc, suffix in (("idle", ""), ("loaded", "_loaded")):
            m = lat[sc]["median"]
            lp, ct = m[path], m["cyclictest"]
            r[f"cyclictest_p99_us{suffix}"], r[f"cyclictest_p999_us{suffix}"] = ct["p99"], ct["p99.9"]
            for lat_key, name in (("sleep", "loop_sleep"), ("write", "loop_write_latency"), ("wake", "loop")):
                r[f"{name}_p99_us{suffix}"], r[f"{name}_p999_us{suffix}"] = lp[lat_key]["p99"], lp[lat_key]["p99.9"]
                r[f"{name}_p99_over_cyclictest{suffix}"] = lp["ratio"][lat_key]["p99"]
                r[f"{name}_p999_over_cyclictest{suffix}"] = lp["ratio"][lat_key]["p99.9"]
            worst = max(lat["paths"], key=lambda p: m[p]["overruns_per_1e4"])
            r[f"overruns_per_1e4_{sc}"] = m[worst]["overruns_per_1e4"]
            r[f"cyclictest_beyond_slack_per_1e4_{sc}"] = m[worst]["cyclictest_beyond_slack_per_1e4"]
            r[f"overruns_worst_path_{sc}"] = worst
            r[f"cyclictest_late_per_1e4_{sc}"] = ct["late_per_1e4"]
        r["spin_cpu_per_s"] = {f"{s['spin_us']:g}us": s["cpu_per_s"] for s in lat["spin"]}
    if cost:
        for k in ("cycle_whole_p99_us", "housekeeping_p99_us", "cycle_compute_p99_us", "cycle_whole_worst_controller"):
            r[k] = cost.get(k)
        if "sim" in cost["paths"]:
            r["cycle_whole_p99_us_sim"] = max(v["cycle"]["p99"] for v in cost["paths"]["sim"].values())
    if sim:
        r["batch_1000x2s_wall_s"] = sim.get("batch_1000x2s_wall_s")
        r["single_nonlinear_realtime_factor"] = sim.get("single_nonlinear_realtime_factor")
    return r


def targets(r: dict[str, Any]) -> list[dict[str, Any]]:
    def row(what: str, measured: str | None, limit: str, ok: bool | None) -> dict[str, Any]:
        return {"target": what, "measured": measured, "limit": limit,
                "status": "not measured" if ok is None else ("reached" if ok else "missed")}

    g, rows = r.get, []
    w, c = g("loop_write_latency_p99_us"), g("cyclictest_p99_us")
    rows.append(row("deadline-to-write p99 <= cyclictest p99 + 150 us (idle, same repeats)",
                    None if w is None else f"{w:.0f} vs {c:.0f} + 150 us", "<= cyclictest + 150",
                    None if w is None else w <= c + 150))
    s = g("loop_sleep_p99_us")
    rows.append(row("sleep-return p99 <= 1.5 x cyclictest p99 (idle, same repeats)",
                    None if s is None else f"{s:.0f} vs {c:.0f} us (ratio {g('loop_sleep_p99_over_cyclictest'):.2f})",
                    "ratio <= 1.5", None if s is None else s <= 1.5 * c))
    v = g("cycle_whole_p99_us")
    rows.append(row("whole cycle p99, bus path, worst controller", None if v is None else
                    f"{v:.0f} us ({g('cycle_whole_worst_controller')})", "<= 150 us", None if v is None else v <= 150))
    v = g("housekeeping_p99_us")
    rows.append(row("housekeeping p99, bus path", None if v is None else f"{v:.0f} us", "<= 30 us",
                    None if v is None else v <= 30))
    o, b = g("overruns_per_1e4_loaded"), g("cyclictest_beyond_slack_per_1e4_loaded")
    rows.append(row("overruns, other core loaded, against cyclictest beyond the loop's slack",
                    None if o is None else f"{o:.2f} vs {b:.2f} per 1e4", "<= 1.5 x cyclictest",
                    None if o is None else o <= 1.5 * b))
    rows.append(row("overruns, other core loaded, absolute (where the machine allows: cyclictest beyond the "
                    "slack <= 1 per 1e4)", None if o is None else f"{o:.2f} per 1e4 (cyclictest {b:.2f})",
                    "<= 1 per 1e4", None if o is None else o <= 1))
    v = g("batch_1000x2s_wall_s")
    rows.append(row("batch of 1000 nonlinear closed loops, 2 s each", None if v is None else f"{v:.1f} s",
                    "<= 60 s", None if v is None else v <= 60))
    v = g("single_nonlinear_realtime_factor")
    rows.append(row("single nonlinear closed loop, real-time factor", None if v is None else f"{v:.1f}",
                    ">= 10", None if v is None else v >= 10))
    return rows


def notes(r: dict[str, Any], data: dict[str, dict | None]) -> list[str]:
    """What the figures say, each sentence computed from this report's data."""
    out: list[str] = []
    lat, cost = data.get("loop_latency"), data.get("cycle_cost")
    st = {t["target"].split(" (")[0].split(",")[0]: t["status"] for t in r["targets"]}
    if r["machine_state"] == "loaded":
        worst = max(((k, p) for k, p in r["measured"].items() if p["date"]),
                    key=lambda kv: (kv[1]["load_average_start"] or [0])[0])
        out.append(f"Loaded machine: {worst[0]} started at a 1-min load average of "
                   f"{worst[1]['load_average_start'][0]} on {data[worst[0]]['machine']['cores']} cores (quiet means "
                   f"<= {QUIET_LOAD:g}). Every figure here is pessimistic; rerun on a quiet machine.")
    if lat:
        p, m = r["loop_path"], lat["idle"]["median"]
        lp, ct = m[p], m["cyclictest"]
        out.append(f"Idle, {PATH_LABEL[p]}: the loop's sleep returned p50 {lp['sleep']['p50']:.0f} / p99 "
                   f"{lp['sleep']['p99']:.0f} us late against cyclictest's {ct['p50']:.0f} / {ct['p99']:.0f} us; the "
                   f"{lat.get('spin_us', 200):.0f} us spin brings the wake to p50 {lp['wake']['p50']:.0f} "
                   f"/ p99 {lp['wake']['p99']:.0f} us, and the command leaves p50 {lp['write']['p50']:.0f} / p99 "
                   f"{lp['write']['p99']:.0f} us after the deadline: the compute from read to write is p50 "
                   f"{lp['compute']['p50']:.0f} / p99 {lp['compute']['p99']:.0f} us.")
        for sc in ("idle", "loaded"):
            for path in lat["paths"]:
                kinds = [x[path]["overrun_kinds"] for x in lat[sc]["runs"]]
                mm = lat[sc]["median"][path]
                out.append(f"Overruns, {sc}, {PATH_LABEL[path]}: {sum(k['late_wake'] for k in kinds)} woke more than "
                           f"a period late, {sum(k['in_cycle'] for k in kinds)} started late after a cycle whose "
                           f"read+control+write reached {max(k['prev_work_max_us'] for k in kinds):.0f} us (its p99 "
                           f"is {mm['compute']['p99']:.0f}); cyclictest woke later than the loop's slack "
                           f"({mm['slack_us']:.0f} us) {mm['cyclictest_beyond_slack_per_1e4']:.2f} times per 1e4, "
                           f"the loop overran {mm['overruns_per_1e4']:.2f} times per 1e4.")
        sp = {s["spin_us"]: s for s in lat["spin"]}
        if 0 in sp and 200 in sp:
            out.append(f"The 200 us spin costs {100 * (sp[200]['cpu_per_s'] - sp[0]['cpu_per_s']):.1f} % of a core "
                       f"over none; without it the wake is the sleep (p99 {sp[0]['wake']['p99']:.0f} us, against "
                       f"{sp[200]['wake']['p99']:.0f} us with it).")
        if lat.get("foreign_rt_seconds"):
            top = sorted(lat["foreign_rt_seconds"].items(), key=lambda kv: -kv[1])[:3]
            out.append("Other real-time processes ran during the latency runs (priority, command: seconds seen): "
                       + "; ".join(f"`{k}`: {v}" for k, v in top) + ".")
    out += placement_notes(lat, cost)
    if cost and st.get("whole cycle p99") == "missed":
        kind, path = cost["cycle_whole_worst_controller"], cost["bus_path"]
        ph = cost["paths"][path][kind]["phases"]
        prof = (cost.get("profile") or {}).get(path, {})
        top = ", ".join(f"{e['function'].split(' ')[0]} {e['pct']} %" for e in prof.get("inclusive", [])[1:6])
        out.append(f"Whole cycle ({kind}, {PATH_LABEL[path]}): p99 {cost['cycle_whole_p99_us']:.0f} us; phases p99 "
                   + ", ".join(f"{k} {v['p99']:.0f}" for k, v in ph.items()) + " us."
                   + (f" Profile, inclusive share of the cycle: {top}." if top else ""))
    if cost and st.get("housekeeping p99") == "missed":
        path = cost["bus_path"]
        hk = {k: v["phases"]["housekeeping"] for k, v in cost["paths"][path].items()}
        out.append("Housekeeping (status snapshot at 10 Hz, sd_notify, watchdog, gc at 1 Hz): p50 / p99 / max "
                   + ", ".join(f"{k} {v['p50']:.0f} / {v['p99']:.0f} / {v['max']:.0f}" for k, v in hk.items())
                   + " us: 1 cycle in 100 takes the status snapshot, so its cost sets the p99.")
    return out


def placement_notes(lat: dict | None, cost: dict | None) -> list[str]:
    """Where the loop, cyclictest and sim-plant ran, as the runs recorded it (older JSONs did not)."""
    seen: dict[str, list[dict]] = {}
    for sc in ("idle", "loaded"):
        for rep in (lat or {}).get(sc, {}).get("runs", []):
            for path in lat["paths"]:
                if "placement" in rep[path]:
                    seen.setdefault(placement_text(rep[path]["placement"]), []).append(rep[path])
    for kinds in (cost or {}).get("paths", {}).values():
        for r in kinds.values():
            if "placement" in r:
                seen.setdefault(r["placement"], []).append(r)
    if not seen:
        return []
    runs = [r for rs in seen.values() for r in rs]
    late = [r["dsp_max_late_ms"] for r in runs if r.get("dsp_max_late_ms") is not None]
    trips = sum(r.get("dsp_watchdog_trips") or 0 for r in runs)
    text = (f"Placement, as the kernel had it in each run: {'; '.join(f'{k} ({len(v)} runs)' for k, v in seen.items())}. "
            "On the bus path sim-plant (the emulated DSP) runs on the other core, as a DSP is other hardware: it "
            "cannot take the loop's CPU, so the loop's figures are the loop's.")
    if late:
        text += (f" sim-plant's own 1 kHz tick was late by at most {max(late):.1f} ms (median over the runs "
                 f"{sorted(late)[len(late) // 2]:.2f} ms), its watchdog tripped {trips} times.")
    if lat:
        text += f" cyclictest ran on CPU {lat['loop_cpu']} at SCHED_FIFO {lat['priority']}, as the loop."
    out = [text]
    shares = {r["prefetch"] for r in runs if r.get("prefetch")}
    if shares:
        out.append(f"On the bus path the rig took the frames that arrived in the first {max(shares):.0%} of the spin "
                   "(realtime.prefetch): that receive ran before the deadline, in no phase and not in the whole "
                   "cycle; the deadline-to-write latency includes what it saves, `read` is the last poll.")
    return out


# -- REPORT.md --------------------------------------------------------------------------

def _f(v: Any, fmt: str = ".0f") -> str:
    return "n/a" if v is None else format(v, fmt)


def _row(label: str, f: dict) -> str:
    return f"| {label} | " + " | ".join(_f(f[k]) for k in ("p50", "p99", "p99.9", "max")) + " |"


def _latency(lat: dict) -> list[str]:
    out = ["## 1. Latency: the loop against cyclictest, like for like", "",
           (f"{lat['repeats']} repeat(s) of {lat['cycles']} cycles (1 ms), each run back to back with cyclictest, "
            f"SCHED_FIFO {lat['priority']} on CPU {lat['loop_cpu']}; medians over the repeats, ratios the median of "
            "the per-repeat ratios. The loop's figures are Loop.run's own LoopStats. us; percentiles are upper "
            "edges of 1 us bins for all."), ""]
    for sc, title in (("idle", "Idle"), ("loaded", f"Loaded (a hog on CPU {lat['hog_cpu']})")):
        m = lat[sc]["median"]
        out += [f"**{title}**", "", "| | p50 | p99 | p99.9 | max |", "|---|--:|--:|--:|--:|",
                _row("cyclictest", m["cyclictest"])]
        for p in lat["paths"]:
            for k in LAT:
                out.append(_row(f"{PATH_LABEL[p]}: {LAT_LABEL[k]}", m[p][k]))
                out.append("| &nbsp;&nbsp;ratio to cyclictest | " + " | ".join(
                    f"{m[p]['ratio'][k][q]:.2f}" for q in ("p50", "p99", "p99.9", "max")) + " |")
        out += ["", "Overruns and the stall histogram (per 1e4 cycles; cyclictest's wake-ups and the loop's wake "
                "latency later than each edge, from the same repeat):", "",
                "| repeat, path | loop overruns | cyclictest beyond the slack (slack) | > 100 | > 200 | > 500 | > 1000 | "
                "> 2000 us |", "|---|--:|--:|--:|--:|--:|--:|--:|"]
        for i, rep in enumerate(lat[sc]["runs"]):
            for p in lat["paths"]:
                c = rep[f"{p}_vs_cyclictest"]
                st = c["stalls_per_1e4"]
                out.append(f"| {i + 1}, {PATH_LABEL[p]} | {c['overruns_per_1e4']:.2f} | "
                           f"{c['cyclictest_beyond_slack_per_1e4']:.2f} ({c['slack_us']:.0f} us) | " +
                           " | ".join(f"{st['cyclictest'][e]:.1f} / {st['loop_wake'][e]:.1f}" for e in st["cyclictest"])
                           + " |")
        out += ["", "(stall columns: cyclictest / loop)", ""]
    out += ["The spin: CPU of the loop process per wall second and the latency it buys (in-process sim, "
            f"{lat.get('spin_cycles')} cycles each):", "",
            "| spin [us] | CPU [% of a core] | sleep p99 | wake p99 | write p99 | overruns / 1e4 |",
            "|--:|--:|--:|--:|--:|--:|"]
    out += [f"| {s['spin_us']:.0f} | {100 * s['cpu_per_s']:.1f} | {s['sleep']['p99']:.0f} | {s['wake']['p99']:.0f} | "
            f"{s['write']['p99']:.0f} | {s['overruns_per_1e4']:.2f} |" for s in lat["spin"]]
    return out


def _cost(cost: dict) -> list[str]:
    out = ["## 2. The cycle, phase by phase", "",
           (f"{cost['cycles']} cycles per controller and path, the daemon's loop at 1 kHz (SCHED_FIFO 50, CPU 0), "
            "LoopStats p50 / p99 in us. `cycle` is the sum of the phases, housekeeping included; `compute` is read "
            "to write per cycle (telemetry). On the in-process sim `read` includes the emulated plant."), ""]
    for path, kinds in cost["paths"].items():
        out += [f"**{PATH_LABEL[path]}**", "", "| | " + " | ".join(kinds) + " |", "|---|" + "--:|" * len(kinds)]
        first = next(iter(kinds.values()))
        for name in (*first["phases"], "cycle", "compute", "write_latency"):
            cells = [(r["phases"][name] if name in r["phases"] else r[name]) for r in kinds.values()]
            out.append(f"| {name} | " + " | ".join(f"{c['p50']:.0f} / {c['p99']:.0f}" for c in cells) + " |")
        out.append("")
    for path, prof in (cost.get("profile") or {}).items():
        if "own" not in prof:
            out += [f"Profile ({path}): {prof.get('error')}", ""]
            continue
        out += [(f"Profile, {PATH_LABEL[path]} ({prof['controller']}; py-spy at 1 kHz: {prof['samples']} samples in the "
                 f"cycle's work, {prof['waiting_samples']} in Timer.wait left out; emulated plant "
                 f"{prof['plant_pct']} %):"), "", "| own % | function | inclusive % | function |", "|--:|---|--:|---|"]
        out += [f"| {a['pct']} | `{a['function']}` | {b['pct']} | `{b['function']}` |"
                for a, b in zip(prof["own"][:12], prof["inclusive"][:12])]
        out.append("")
    return out


def _sim(sim: dict) -> list[str]:
    out = ["## 3. Simulation throughput", "",
           (f"BLAS threads: {sim.get('blas_threads')}. Wall and CPU (process_time) seconds; the separate runs are "
            "measured: N scalar runs of the batch's N columns."), "",
           "| plant | N | batch wall / CPU s | separate runs wall / CPU s | x separate (wall) |",
           "|---|--:|--:|--:|--:|"]
    out += [f"| {b['plant']} | {b['N']} | {b['skipped']} | | |" if "skipped" in b else
            f"| {b['plant']} | {b['N']} | {b['wall_s']:.3f} / {b['cpu_s']:.3f} | {b['separate_runs_wall_s']:.3f} / "
            f"{_f(b.get('separate_runs_cpu_s'), '.3f')} | {b['speedup_vs_separate']:.2f} |" for b in sim.get("batch", [])]
    if sim["batch"] and "separate_runs_wall_s" in sim["batch"][0] and "separate_runs_cpu_s" not in sim["batch"][0]:
        out += ["", "**This sim_throughput.json predates the measured separate runs: its 'separate' column is N "
                "times one scalar run, an extrapolation.**"]
    out += ["", "| scalar | wall s | CPU s | sim s / wall s |", "|---|--:|--:|--:|"]
    out += [f"| {p} | {s['wall_s']:.3f} | {s['cpu_s']:.3f} | {s['sim_s_per_wall_s']:.1f} |"
            for p, s in sim.get("scalar", {}).items()]
    ivp = sim.get("solve_ivp") or {}
    if ivp.get("solve_ivp_chosen"):
        out += ["", (f"solve_ivp ({ivp['solve_ivp_chosen']['method']}) on the same closed loop: "
                     f"{ivp['solve_ivp_over_rk4_same_loop_wall']:.1f} x the wall time of pneuservo's RK4; stacked for "
                     f"N = {ivp['batch_N']}: {ivp['solve_ivp_stacked_over_batch_wall']:.1f} x the batch.")]
    return out


def _hal(hal: dict) -> list[str]:
    out = ["## 4. HAL cost per call", "", "| call | median us | p99 us |", "|---|--:|--:|"]
    return out + [f"| {r['name']} | {r['median_us']:.2f} | {r['p99_us']:.2f} |" for r in hal.get("rows", [])]


def _view(view: dict) -> list[str]:
    out = ["## 5. The live view and the loop", "", "| condition | window p99 | p99.9 | overruns |", "|---|--:|--:|--:|"]
    return out + [f"| {k} | {v['window_p99_us']:.0f} | {v['window_p999_us']:.0f} | {v['overruns']} |"
                  for k, v in view.get("summary", {}).items()]


def render(rep: dict) -> str:
    rd = rep["rendered"]
    m = rd["machine"]
    how = ("re-rendered with `--reuse` from the JSONs of earlier runs (each listed with its own date, commit and "
           "load below); nothing was measured by this command" if rd["reuse"] else "measured and rendered")
    out = ["# pneuservo benchmarks", "", f"`{rd['command'].strip()}` {how}, on {rd['date']} at commit "
           f"{rd['commit']}, in {rd['wall_s']:.0f} s.", "",
           (f"Machine: {m['cpu']}, {m['cores']} cores ({m['virtualisation']}), Linux {m['kernel']}, Python "
            f"{m['python']}. **Machine state: {rep['machine_state']}** (1-min load average at each script's start; "
            f"quiet means <= {QUIET_LOAD:g})."), "",
           "| JSON | date | commit | load average at start -> end | wall s | command |", "|---|---|---|---|--:|---|"]
    out += [f"| {k}.json | {p['date']} | {(p['commit'] or '')[:12]} | {p['load_average_start']} -> "
            f"{p['load_average_end']} | {_f(p['wall_s'])} | `{p['command']}` |" if p["date"] else
            f"| {k}.json | not recorded: an older JSON, its figures unverified | | | | |"
            for k, p in rep["measured"].items()]
    out += ["", "## Targets", "", "| target | measured | limit | status |", "|---|---|---|---|"]
    out += [f"| {t['target']} | {t['measured'] or 'n/a'} | {t['limit']} | {t['status']} |" for t in rep["targets"]]
    for name, why in rep.get("problems", {}).items():
        out += ["", f"**{name}: {why}.**"]
    if rep.get("notes"):
        out += ["", "Notes (from the data):", ""] + [f"- {n}" for n in rep["notes"]]
    for key, fn in (("loop_latency", _latency), ("cycle_cost", _cost), ("sim_throughput", _sim),
                    ("hal_cost", _hal), ("view_latency", _view)):
        if rep.get(key):
            out += [""] + fn(rep[key])
    out += ["", "Raw figures: report.json (the keys at the top level, every run below them).", ""]
    return "\n".join(out)
