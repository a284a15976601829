"""benchmarks/faults.py in its reduced form (--quick: three trials, one attack), so that the fault
report's harness cannot rot: every row measured, in process and over the bus, and the attack
compared with a quiet run of the same report."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from conftest import REPO
from benchmarks.faults import QUICK


@pytest.mark.slow
def test_quick_fault_report_measures_every_row(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "benchmarks.faults", "--out", str(tmp_path), "--quick"], cwd=REPO,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads((tmp_path / "faults.json").read_text())
    h = report["header"]
    assert h["commit"] and h["date"] and h["loadavg"] and "--quick" in h["command"]
    assert "bus_error" not in report, report.get("bus_error")
    rows = report["faults"]
    for where in ("in process", "bus"):
        mine = [r for r in rows if r["where"] == where]
        assert {r["trial"] for r in mine} == set(QUICK), where
        for r in mine:  # measured from the injection, against a stated bound
            assert r["fault"] is not None and r["bound"] and r["source"], r
            assert -0.002 <= r["fault"] <= 1.0 and r["dsp_safe"] is not None, r
    # in simulated time the figures are exact: each within its bound
    assert all(r["ok"] for r in rows if r["where"] == "in process"), [r for r in rows if not r["ok"]]
    codes = {r["code"] for r in rows if r["where"] == "bus"}
    assert {101, 104, 204, 202} <= codes
    runs = {a["name"]: a for a in report["attacks"]}
    assert set(runs) == {"quiet", "forged"}
    for a in runs.values():
        assert a["max_error_mm"] is not None and a["overruns"] is not None, json.dumps(a)  # whole, not truncated
    assert runs["forged"]["sent"] > 100 and runs["quiet"]["applied"] == 0
    md = (tmp_path / "faults.md").read_text()
    assert "| 202 | dsp_watchdog | command_loss | bus |" in md and "| forged |" in md


def test_a_trial_provokes_every_fault_code():
    """Issue 11's report provokes every code: a code added to FaultCode without a trial (105 had
    none until issue 10's fallback got two) would show in the report only as a row without figures."""
    from benchmarks.fault_trials import uncovered

    assert uncovered() == []


def test_the_report_measures_where_the_safe_output_takes_the_piston():
    """docs/daemon.md, "Fault levels": the safe output exhausts chamber 1 at once and chamber 2
    through the regulator's lag. After the oscillation of a forced k1 (405, disable) chamber 2's
    charge drives the piston into the chamber-1 end stop; after the overruns' quick stop (402,
    stop) the piston was braked first and stays."""
    from benchmarks.fault_trials import TRIALS
    from benchmarks.faults import run_trial
    from pneuservo.config.loader import load

    cfg = load(None)
    trials = {t.name: t for t in TRIALS}
    osc = run_trial(cfg, trials["oscillation"])[0].extra["after_safe"]
    assert osc["end_stop"] == "x = 0" and osc["travel"] == pytest.approx(osc["x_safe"], abs=1e-4), osc
    assert osc["v_peak"] > 1.0 and 0 < osc["end_stop_speed"] <= osc["v_peak"], osc
    stop = run_trial(cfg, trials["overruns"])[0].extra["after_safe"]
    assert stop["end_stop"] is None and stop["travel"] < 1e-3, stop
    assert 0 < stop["x_safe"] < cfg.simulator.nonlinear.cylinder.stroke
