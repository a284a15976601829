"""The gain search: its cost, its claim constraints, its output, and the CLI's guard of the live config."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import yaml

from pneuservo import config, metrics, paper, sim
from pneuservo.cli.main import main as cli
from pneuservo.commission import acceptance, tune
from pneuservo.config.schema import ControllerConfig
from pneuservo.config.typed import build

FIG = {f.key: f for f in paper.FIGURES}
LINEAR_ONLY = tune.Settings(draws=2, nonlinear=False, generations=2, population=3,
                            figures=(FIG["fig3"], FIG["fig5"]), duration=0.5)
# Every figure a claim reads, shortened: the claims are computed, the nonlinear plant runs on seed 0.
# 0.9 s: the 50 mm step at 0.1 s stays inside 0.1 mm after at most 0.5 s (seed 0 is the slowest,
# stick-slip without the valve's chatter; docs/control.md section 1), and the claims read its end.
CLAIMED = tune.Settings(draws=1, seeds=(0,), generations=1, population=2, duration=0.9,
                        figures=tuple(FIG[k] for k in ("fig3", "fig5", "model", "fig10")))


@pytest.fixture(scope="module")
def cfg():
    return config.load()


@pytest.fixture(scope="module")
def claimed(cfg):
    return tune.baseline(cfg, CLAIMED)


def test_cost_is_zero_for_the_configured_gains_and_punishes_bad_ones(cfg):
    runs = tune.trials("dsc", LINEAR_ONLY)
    assert len(runs) == 2 * 2 * 2 * 2  # 2 figures x 2 cases x 2 feedbacks x 2 models, linear only
    ref = tune.simulate(cfg, "dsc", [cfg.controller.dsc], runs, LINEAR_ONLY)
    again = tune.simulate(cfg, "dsc", [cfg.controller.dsc], runs, LINEAR_ONLY)
    assert np.array_equal(ref, again, equal_nan=True)  # common random numbers: deterministic
    agg = tune.aggregate(runs, ref)[1]
    assert tune.cost(agg, agg[0])[0] == 0.0
    sluggish = dataclasses.replace(cfg.controller.dsc, k1=5.0, k2=5.0, k3=5.0)
    m = tune.simulate(cfg, "dsc", [sluggish, cfg.controller.dsc], runs, LINEAR_ONLY)
    J = tune.cost(tune.aggregate(runs, m)[1], agg[0])
    assert J[0] > 0.5 and J[1] == 0.0  # columns do not leak into each other


def test_slew_limit_is_penalised(cfg):
    runs = tune.trials("pid", LINEAR_ONLY)
    base = tune.simulate(cfg, "pid", [cfg.controller.pid], runs, LINEAR_ONLY)[0]
    strict = dataclasses.replace(LINEAR_ONLY, slew=1e5)  # 1 bar/s: every real move violates it
    tight = tune.simulate(cfg, "pid", [cfg.controller.pid], runs, strict)[0]
    slew = tune.METRICS.index("slew_excess")
    assert np.all(base[:, slew] == 0.0) and np.all(tight[:, slew] > 0.3)  # the default PID keeps 5e7 Pa/s
    assert np.array_equal(tight[:, :slew], base[:, :slew], equal_nan=True)  # the limit only scores


def test_cost_weighs_every_metric_and_skips_those_that_do_not_apply():
    ref = np.array([[1e-3, 2e-3, 0.01, 0.2, 1e-4, 2e5, 10.0, 0.0],            # a step
                    [1e-3, 2e-3, np.nan, np.nan, 1e-4, 2e5, 10.0, 0.0]])      # a sine: no step metrics
    w = tune.WEIGHTS
    total = 2 * w.sum() - w[2] - w[3]
    over = ref.copy()
    over[0, 2] = 0.04  # 4x the overshoot
    assert tune.cost(over[None], ref)[0] == pytest.approx(w[2] * math.log(4) / total)
    chatter = ref.copy()
    chatter[:, 6] = 40.0
    assert tune.cost(chatter[None], ref)[0] == pytest.approx(2 * w[6] * math.log(4) / total)
    tiny = ref.copy()
    tiny[0, 4] = 1e-9  # below the 1 um floor: counts as the floor, not as a 1e5 improvement
    assert tune.cost(tiny[None], ref)[0] == pytest.approx(w[4] * math.log(1e-6 / 1e-4) / total)
    slewing = ref.copy()
    slewing[1, 7] = 0.01  # 1 % mean slew excess on the sine, against none (the 0.1 % floor)
    assert tune.cost(slewing[None], ref)[0] == pytest.approx(w[7] * math.log(10) / total)


def test_mean_over_seeds_and_divergence():
    case = paper.Case("c", "step:height=0.05,time=0", duration=1.0)
    runs = [tune.Trial("f", case, "nonlinear", "estimated", seed) for seed in (0, 1, 2)]
    m = np.ones((1, 3, len(tune.METRICS))) * 1e-3
    m[0, :, 3] = [0.1, 0.2, math.inf]  # never settled: the run's length
    keys, agg = tune.aggregate(runs, m)
    assert keys == [("f", "c", "nonlinear", "estimated", 0)] and agg[0, 0, 3] == pytest.approx((0.1 + 0.2 + 1.0) / 3)
    m2 = np.concatenate([m, m], axis=0)
    m2[1, 1, 1] = 0.2  # 20 cm off
    assert tune.diverged(m2).tolist() == [False, True]


def test_claims_are_hard_constraints(cfg, claimed):
    configured = claimed.claims[0]
    assert len(configured) == 11  # every claim of paper.claims computed
    assert tune.keeps_claims(claimed.claims, claimed.claims)
    runs = claimed.runs["dsc"]
    sluggish = dataclasses.replace(cfg.controller.dsc, k1=5.0, k2=5.0, k3=5.0)
    m = tune.simulate(cfg, "dsc", [sluggish], runs, CLAIMED)[0]
    tables = {k: (claimed.runs[k], claimed.current[k]) for k in tune.SPACES}
    tables["dsc"] = (runs, m)
    now = tune.claims(tables, CLAIMED.seeds)
    rms_16 = now[0][0]
    assert "1.6 Hz" in rms_16.text and not rms_16.holds and rms_16.value > 1.0
    assert not tune.keeps_claims(now, claimed.claims)
    assert not tune.keeps_claims({0: []}, claimed.claims)  # a missing case is no pass
    # A claim the configured gains break on one seed is left to the mean over the seeds there.
    ok, bad = paper.Claim("c", 1.0, 2.0), paper.Claim("c", 3.0, 2.0)
    configured_ = {0: [bad], 1: [ok], tune.MEAN: [ok]}
    assert tune.keeps_claims({0: [dataclasses.replace(bad, value=4.0)], 1: [ok], tune.MEAN: [ok]}, configured_)
    assert not tune.keeps_claims({0: [ok], 1: [bad], tune.MEAN: [ok]}, configured_)
    assert not tune.keeps_claims({0: [ok], 1: [ok], tune.MEAN: [bad]}, configured_)
    assert tune.broken({0: [ok], 1: [bad], tune.MEAN: [bad]}, configured_) == ["c"]
    assert tune.broken({0: [ok], 1: [ok]}, configured_) == ["seed -1: claims not computed"]


def test_search_never_returns_worse_than_configured_and_keeps_constraints(cfg, claimed):
    base = dataclasses.replace(claimed, current=dict(claimed.current))
    r = tune.search(cfg, "dsc", CLAIMED, base=base)
    assert r.cost <= 0.0 and r.evaluations == 1 + 2 and 0 <= r.rejected <= 2
    assert r.history == sorted(r.history, reverse=True)
    tables = {k: (base.runs[k], base.current[k]) for k in tune.SPACES}
    assert tune.keeps_claims(tune.claims(tables, CLAIMED.seeds), base.claims)  # the chosen gains keep them
    assert not tune._valid("mdsc", dataclasses.replace(cfg.controller.mdsc, k3=200.0), cfg)  # (k3 + D/eps) dt >= 0.95
    assert not tune._valid("dsc", dataclasses.replace(cfg.controller.dsc, tau2=0.0015), cfg)


def test_robustness_on_fresh_draws(cfg):
    rb = tune.robustness(cfg, "pid", cfg.controller.pid, LINEAR_ONLY, n=3)
    assert rb["draws"] == 3 and rb["mean"] == 0.0 and rb["better"] == 0 and rb["diverged"] == 0


def test_controller_section_builds_and_reports_lyapunov(cfg):
    g = dataclasses.replace(cfg.controller.dsc, k1=150.0)
    r = tune.Result("dsc", g, -0.1)
    section = tune.controller_section(cfg, {"dsc": r}, "dsc")
    built = build(ControllerConfig, section)
    assert built.kind == "dsc" and built.dsc.k1 == 150.0 and built.pid == cfg.controller.pid
    b, _ = r.lyapunov()
    assert b == pytest.approx(98.5)  # min(k1 - 1, k2 - 3/2, k3 - 1/2) and all(c.holds for c in conds)


def test_acceptance_rows_are_the_scalar_runs(cfg):
    fig = paper.Figure("t", "a short 1.6 Hz sine", (paper.Case("sine", "sine:amplitude=0.1,frequency=1.6",
                                                              duration=0.3),), controllers=("pid", "dsc"))
    tuned = tune.with_gains(cfg, "dsc", dataclasses.replace(cfg.controller.dsc, k1=150.0))
    acc = acceptance.acceptance(cfg, tuned, seeds=(0,), figures=(fig,))
    assert len(acc["rows"]) == len(paper.jobs((fig,))) == 2 * 2 * 2
    assert acc["claims"] == {"default": [], "tuned": []}  # this figure alone does not make the claims
    for _, _, kind, _, _, a, b in acc["rows"]:
        assert (a == b) == (kind != "dsc")  # only DSC's gains differ
    job = next(j for j in paper.jobs((fig,)) if (j.scenario.controller, j.scenario.plant, j.scenario.feedback)
               == ("dsc", "nonlinear", "estimated"))
    d = sim.run(tuned, job.scenario).data
    scalar = metrics.compute(d["t"], d["x_ref"], d["x_true"], d["u"], job.case.eval_from).rms_error
    row = next(r for r in acc["rows"] if r[2:5] == ("dsc", "nonlinear", "estimated"))
    assert row[6] == pytest.approx(scalar, rel=1e-6) and row[6] != row[5]


def test_summarise_counts_wins_and_losses():
    rows = [("f", "c", "dsc", "linear", "ideal", 2.0, 1.0), ("f", "d", "dsc", "linear", "ideal", 1.0, 2.0),
            ("f", "e", "dsc", "linear", "ideal", 1.0, float("nan"))]
    (kind, n, wins, gm), = acceptance.summarise(rows)
    assert (kind, n, wins) == ("dsc", 3, 1) and gm == pytest.approx(1.0)


def test_cli_quick_writes_its_own_file_never_the_config(tmp_path, capsys):
    out = tmp_path / "tuned.yaml"
    assert cli(["tune", "--quick", "--controllers", "dsc", "--out", str(out), "--jobs", "2"]) == 0
    text = capsys.readouterr().out
    assert "Lyapunov" in text and "Monte Carlo" in text
    section = yaml.safe_load(out.read_text())["controller"]
    assert build(ControllerConfig, section).kind == "dsc"
    live = tmp_path / "live.yaml"
    live.write_text("controller: {kind: pid}\n")
    assert cli(["tune", "--quick", "--config", str(live), "--out", str(live)]) == 2
    assert live.read_text() == "controller: {kind: pid}\n"
