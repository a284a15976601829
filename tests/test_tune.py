"""The gain search: its cost, its constraints, its output, and the CLI's guard of the live config."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import yaml

from pneuservo import config
from pneuservo.cli.main import main as cli
from pneuservo.commission import tune
from pneuservo.config.schema import ControllerConfig
from pneuservo.config.typed import build

LINEAR_ONLY = tune.Settings(draws=1, nonlinear=False, generations=2, population=3,
                            scenarios=tuple(dataclasses.replace(s, duration=0.5) for s in tune.SCENARIOS))


@pytest.fixture(scope="module")
def cfg():
    return config.load()


def test_cost_is_zero_for_the_configured_gains_and_punishes_bad_ones(cfg):
    ref = tune.evaluate((cfg, "dsc", cfg.controller.dsc, LINEAR_ONLY))
    assert ref.shape == (2 * len(LINEAR_ONLY.scenarios),)
    again = tune.evaluate((cfg, "dsc", cfg.controller.dsc, LINEAR_ONLY))
    assert np.array_equal(ref, again)  # common random numbers: deterministic
    assert tune.cost(ref, ref) == 0.0
    sluggish = dataclasses.replace(cfg.controller.dsc, k1=5.0, k2=5.0, k3=5.0)
    assert tune.cost(tune.evaluate((cfg, "dsc", sluggish, LINEAR_ONLY)), ref) > 0.5


def test_slew_limit_is_penalised(cfg):
    base = tune.evaluate((cfg, "pid", cfg.controller.pid, LINEAR_ONLY))
    strict = dataclasses.replace(LINEAR_ONLY, slew=1e5)  # 1 bar/s: every real move violates it
    tight = tune.evaluate((cfg, "pid", cfg.controller.pid, strict))
    assert np.all(tight[0::2] > base[0::2])
    assert np.array_equal(tight[1::2], base[1::2])  # the tracking terms do not depend on the limit


def test_search_never_returns_worse_than_configured_and_keeps_constraints(cfg):
    for kind in ("pid", "mdsc"):
        r = tune.search(cfg, kind, LINEAR_ONLY)
        assert r.cost <= 0.0 and r.evaluations == 1 + 2 * 3
        assert r.history == sorted(r.history, reverse=True)
    assert not tune._valid("mdsc", dataclasses.replace(cfg.controller.mdsc, k3=200.0), cfg)  # (k3 + D/eps) dt >= 0.95
    assert not tune._valid("dsc", dataclasses.replace(cfg.controller.dsc, tau2=0.0015), cfg)


def test_controller_section_builds_and_reports_lyapunov(cfg):
    g = dataclasses.replace(cfg.controller.dsc, k1=150.0)
    r = tune.Result("dsc", g, -0.1)
    section = tune.controller_section(cfg, {"dsc": r}, "dsc")
    built = build(ControllerConfig, section)
    assert built.kind == "dsc" and built.dsc.k1 == 150.0 and built.pid == cfg.controller.pid
    b, conds = r.lyapunov()
    assert b == pytest.approx(98.5)  # min(k1 - 1, k2 - 3/2, k3 - 1/2) and all(c.holds for c in conds)


def test_summarise_counts_wins_and_losses():
    rows = [("f", "c", "dsc", "linear", "ideal", 2.0, 1.0), ("f", "d", "dsc", "linear", "ideal", 1.0, 2.0),
            ("f", "e", "dsc", "linear", "ideal", 1.0, float("nan"))]
    (kind, n, wins, gm), = tune.summarise(rows)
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
