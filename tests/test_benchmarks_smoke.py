"""The benchmarks run and write their JSON (tiny settings; no assertion on any speed), and
their parsers compute the right figures from known input."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from conftest import REPO

BENCH = REPO / "benchmarks"
sys.path.insert(0, str(BENCH))

import cycle_cost
import daemon_runs
import placement
import report
import rt_env
import run_all

CYCLICTEST_OUT = """# /dev/cpu_dma_latency set to 0us
# Histogram
{rows}
# Total: {total:09d}
# Min Latencies: 00010
# Avg Latencies: 00020
# Max Latencies: 02500
# Histogram Overflows: 00002
# Histogram Overflow at cycle number:
# Thread 0: 00007 00500
"""


def synthetic_cyclictest() -> str:
    counts = {10: 500, 20: 480, 100: 15, 1500: 1}  # and 2 overflows: 998 samples
    rows = "\n".join(f"{k:06d} {counts.get(k, 0):06d}" for k in range(rt_env.HIST_US))
    return CYCLICTEST_OUT.format(rows=rows, total=sum(counts.values()))


def test_cyclictest_histogram_percentiles():
    h = rt_env.parse_cyclictest(synthetic_cyclictest())
    assert h["n"] == 996 + 2 and h["overflow"] == 2 and h["max_us"] == 2500 and h["min_us"] == 10
    f = rt_env.hist_figures(h)
    # ranks: p50 = 499th -> bin 10 (upper edge 11); p99 = 989th -> bin 100 (cum 995); p99.9 = 998th -> overflow
    assert f == {"p50": 11.0, "p99": 101.0, "p99.9": 2500.0, "max": 2500.0}


def test_cyclictest_real_run():
    r = rt_env.cyclictest(200)
    assert r["cycles"] == 200
    assert 0 < r["p50"] <= r["p99"] <= r["p99.9"] <= r["max"]
    assert 0 <= r["late_per_1e4"] <= 1e4


def test_profile_summary_counts_only_the_cycle():
    stacks = [
        ("main (a.py:1);Loop.run (pneuservo/daemon/loop.py:10);Rig.read (hal/rig.py:5);"
        "EmulatedDSP.tick (hal/sim/dsp.py:7) 30"),
        "main (a.py:1);Loop.run (pneuservo/daemon/loop.py:12);Drive.step (pneuservo/daemon/drive.py:3) 60",
        "main (a.py:1);Loop.run (pneuservo/daemon/loop.py:14) 10",
        "main (a.py:1);open_rig (pneuservo/daemon/loop.py:80) 500",  # start-up: not in the cycle
    ]
    raw = "\n".join(stacks)
    p = cycle_cost.summarise_profile(raw)
    assert p["samples"] == 100 and p["plant_pct"] == 30.0
    assert p["own"][0] == {"function": "Drive.step (pneuservo/daemon/drive.py)", "pct": 60.0}
    incl = {e["function"]: e["pct"] for e in p["inclusive"]}
    assert incl["Loop.run (pneuservo/daemon/loop.py)"] == 100.0 and incl["Rig.read (hal/rig.py)"] == 30.0


@pytest.mark.slow
def test_cycle_cost_quick(tmp_path):
    """Every controller on both paths, from the daemon loop's own statistics."""
    out = tmp_path / "cycle_cost.json"
    assert cycle_cost.main(["--quick", "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert set(res["paths"]) == {"udp", "sim"} and res["commit"] and res["machine"]["load_average_end"]
    for path, kinds in res["paths"].items():
        assert set(kinds) == set(cycle_cost.KINDS)
        for kind, r in kinds.items():
            # every 1 ms slot of the 0.5 s run was run or skipped as missed (a loaded machine's stall)
            assert r["cycles"] + r["missed"] >= 450 and r["cycles"] > 250, (path, kind)
            # the whole cycle is the sum of the phases, cycle by cycle: its max bounds theirs
            assert all(0 < ph["max"] <= r["cycle"]["max"] + 1 for name, ph in r["phases"].items()
                       if name != "commands"), (path, kind)
            assert r["write_latency"]["p50"] >= r["compute"]["p50"] - 1  # the write comes after the compute
    bus = res["paths"]["udp"]
    assert {r["prefetch"] for r in bus.values()} == {0.5} and {r["prefetch"] for r in res["paths"]["sim"].values()} == {0}
    for r in bus.values():  # as the kernel had it: the emulated DSP on the other core, never the loop's
        assert r["placement"] == (f"loop CPU {rt_env.LOOP_CPU} SCHED_FIFO {rt_env.PRIORITY}, sim-plant CPU "
                                  f"{daemon_runs.DSP_CPU} SCHED_FIFO {daemon_runs.DSP_PRIORITY}"), r["placement"]
    assert res["cycle_whole_p99_us"] == max(r["cycle"]["p99"] for r in bus.values())
    assert res["housekeeping_p99_us"] == max(r["phases"]["housekeeping"]["p99"] for r in bus.values())


def test_stall_counts_beyond_the_slack():
    h = {"hist": {"10": 5, "700": 2, "1500": 1}, "overflow": 3}
    assert rt_env.beyond(h, 650) == 6 and rt_env.beyond(h, 700) == 6 and rt_env.beyond(h, 701) == 4
    assert rt_env.beyond(h, 2000) == 3


@pytest.mark.slow
def test_loop_latency_quick_and_report(tmp_path):
    """loop_latency end to end (cyclictest, the loop on the sim and on udp_multicast, loaded,
    the spin sweep), then run_all rendering the report from it with --reuse; the other
    JSONs are absent here, which the report must say."""
    subprocess.run([sys.executable, str(BENCH / "loop_latency.py"), "--quick", "--out",
                    str(tmp_path / "loop_latency.json")], cwd=REPO, check=True, timeout=300)
    lat = json.loads((tmp_path / "loop_latency.json").read_text())
    assert lat["commit"] and lat["date"] and lat["command"].startswith("python benchmarks/loop_latency.py --quick")
    for sc in ("idle", "loaded"):
        rep = lat[sc]["runs"][0]
        assert rep["cyclictest"]["cycles"] == 1000
        for p in ("sim", "udp"):
            f = rep[p]
            assert f["cycles"] >= 900 and f["frames"] > 900, (sc, p)  # on udp: the loop heard sim-plant
            for k in ("sleep", "wake", "write"):
                assert f[k]["p50"] <= f[k]["p99"] <= f[k]["max"], (sc, p, k)
            assert f["write"]["p50"] > f["wake"]["p50"]  # the command leaves after the wake
            c = rep[f"{p}_vs_cyclictest"]
            assert c["slack_us"] == pytest.approx(1000 - f["cycle"]["p99"], abs=0.1)
            assert c["cyclictest_beyond_slack"] == rt_env.beyond(rep["cyclictest"], c["slack_us"])
            assert c["ratio"]["sleep"]["p99"] == pytest.approx(f["sleep"]["p99"] / rep["cyclictest"]["p99"], rel=1e-2)
    assert [r["spin_us"] for r in lat["spin"]] == [0.0, 200.0]
    assert all(0 < r["cpu_per_s"] < 1.5 for r in lat["spin"])
    assert run_all.main(["--reuse", "--out-dir", str(tmp_path)]) == 1  # the other JSONs are missing
    rep = json.loads((tmp_path / "report.json").read_text())
    assert set(report.KEYS) <= set(rep)
    assert rep["loop_write_latency_p99_us"] == lat["idle"]["median"]["udp"]["write"]["p99"]
    assert rep["cyclictest_p99_us"] == lat["idle"]["median"]["cyclictest"]["p99"]
    assert rep["date"] == lat["date"] and rep["commit"] == lat["commit"] and rep["rendered"]["reuse"]
    assert rep["batch_1000x2s_wall_s"] is None and "sim_throughput" in rep["problems"]
    md = (tmp_path / "REPORT.md").read_text()
    assert "re-rendered with `--reuse`" in md and lat["date"] in md and "not measured" in md
    assert f"Placement, as the kernel had it in each run: loop CPU {rt_env.LOOP_CPU} SCHED_FIFO" in md
    assert "arrived in the first 50% of the spin (realtime.prefetch)" in md  # the bus path's runs took it


def test_placement_reads_back_both_placements(tmp_path):
    """The A/B runs sim-plant where it says, as the kernel reports it, and both loops ran."""
    out = tmp_path / "placement.json"
    assert placement.main(["--cycles", "600", "--repeats", "1", "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    for label, cpu in placement.PLACES.items():
        (row,) = res["runs"][label]
        assert f"sim-plant CPU {cpu} SCHED_FIFO {daemon_runs.DSP_PRIORITY}" in row["placement"], row
        assert row["cycle"]["p50"] > 0 and row["dsp_max_late_ms"] is not None
    assert set(res["ratio_same_over_other"]) == {f"{k} {q}" for k in ("cycle", "read", "write") for q in ("p50", "p99")}


def test_run_all_names_a_missing_script(tmp_path):
    data, why = run_all.run_script("no_such_benchmark", [], tmp_path / "x.json", log=lambda s: None)
    assert data is None and "benchmarks/no_such_benchmark.py is not there" in why


@pytest.mark.slow
def test_sim_throughput_stays_inside_its_budget_and_says_what_it_skipped(tmp_path):
    """A budget too small for the N = 10 batches: they are skipped and named, never extrapolated,
    and the report renders the skipped rows."""
    out = tmp_path / "sim_throughput.json"
    subprocess.run([sys.executable, str(BENCH / "sim_throughput.py"), "--quick", "--budget", "0.01", "--out",
                    str(out)], cwd=REPO, check=True, timeout=600, capture_output=True)
    sim = json.loads(out.read_text())
    rows = {(r["plant"], r["N"]): r for r in sim["batch"]}
    assert set(rows) == {("linear", 1), ("linear", 10), ("nonlinear", 1), ("nonlinear", 10)}
    for plant in ("linear", "nonlinear"):
        assert rows[(plant, 1)]["wall_s"] > 0 and "skipped" not in rows[(plant, 1)]
        assert rows[(plant, 10)]["skipped"].startswith("skipped: predicted") and "wall_s" not in rows[(plant, 10)]
    assert len(sim["skipped"]) == 2 and sim["budget_s"] == 0.01 and sim["batch_1000x2s_wall_s"] is None
    assert any("skipped: predicted" in line for line in report._sim(sim))
