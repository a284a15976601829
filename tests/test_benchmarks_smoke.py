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


def test_cycle_cost_quick(tmp_path):
    out = tmp_path / "cycle_cost.json"
    assert cycle_cost.main(["--quick", "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert set(res["paths"]) == {"inproc", "can"}
    for path, kinds in res["paths"].items():
        assert set(kinds) == set(cycle_cost.KINDS)
        for kind, rows in kinds.items():
            for name in ("read", "step", "write", "telemetry", "estimator", "controller", "safety", "full cycle"):
                assert rows[name]["median_us"] > 0, (path, kind, name)
            # the parts cannot cost more than the whole they are timed inside
            assert rows["estimator"]["median_us"] + rows["safety"]["median_us"] < rows["step"]["median_us"]
    assert "plant" in res["paths"]["inproc"]["mdsc"] and "decode" in res["paths"]["can"]["mdsc"]
    assert res["cycle_compute_p99_us"] == res["paths"]["can"][res["controller"]]["full cycle"]["p99_us"]


@pytest.mark.slow
def test_loop_latency_quick_and_report(tmp_path):
    """loop_latency end to end (cyclictest, the loop on the sim and on udp_multicast, loaded,
    the spin sweep), then run_all rendering the report from it; sim_throughput's JSON is
    absent here, which the report must say."""
    subprocess.run([sys.executable, str(BENCH / "loop_latency.py"), "--quick", "--out",
                    str(tmp_path / "loop_latency.json")], cwd=REPO, check=True, timeout=180)
    lat = json.loads((tmp_path / "loop_latency.json").read_text())
    for sc in ("idle", "loaded"):
        for k in ("cyclictest", "sim", "sim_dma", "udp"):  # sim_dma: root holds /dev/cpu_dma_latency
            assert lat[sc][k]["cycles"] >= 250, (sc, k)
            assert lat[sc][k]["p50"] <= lat[sc][k]["max"]
        assert lat[sc]["runs"]["udp"][0]["frames"] > 250  # the loop heard sim-plant over the bus
        assert lat[sc]["ratio_sim"]["p99"] == pytest.approx(lat[sc]["sim"]["p99"] / lat[sc]["cyclictest"]["p99"],
                                                            rel=1e-2, abs=1e-3)  # rounded to 3 places
    assert [r["spin_us"] for r in lat["spin"]] == [0.0, 200.0]
    assert all(0 < r["cpu_per_s"] < 1.5 for r in lat["spin"])
    cycle_cost.main(["--quick", "--out", str(tmp_path / "cycle_cost.json")])
    assert run_all.main(["--reuse", "--out-dir", str(tmp_path)]) == 1  # sim_throughput.json is missing
    rep = json.loads((tmp_path / "report.json").read_text())
    assert set(run_all.KEYS) <= set(rep)
    assert rep["loop_p99_us"] == lat["idle"]["sim"]["p99"]
    assert rep["batch_1000x2s_wall_s"] is None and "sim_throughput" in rep["problems"]
    md = (tmp_path / "REPORT.md").read_text()
    assert "| full cycle compute (read to write) p99 |" in md and "not measured" in md
    assert lat["machine"]["kernel"] in md


def test_run_all_names_a_missing_script(tmp_path):
    data, why = run_all.run_script("no_such_benchmark", [], tmp_path / "x.json", log=lambda s: None)
    assert data is None and "benchmarks/no_such_benchmark.py is not there" in why
