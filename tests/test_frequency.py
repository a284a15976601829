"""Frequency response: margins on loops with known answers, the laws' loops, the ETFE."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pneuservo import config
from pneuservo.cli.main import main as cli
from pneuservo.commission import frequency as fr
from pneuservo.commission import identify as idm
from pneuservo.commission.excitation import Excitation, record

F = np.logspace(-2, 2.5, 4000)


def test_margins_of_an_integrator_loop():
    wc = 2 * math.pi * 5.0
    L = wc / (2j * math.pi * F)
    m = fr.margins(F, L)
    assert m.crossover == pytest.approx(5.0, rel=1e-3)
    assert m.phase_margin == pytest.approx(90.0, abs=0.1)
    assert math.isinf(m.gain_margin) and math.isnan(m.phase_crossover)
    assert m.bandwidth == pytest.approx(5.0, rel=1e-2)  # T = 1/(s/wc + 1)


def test_margins_of_a_third_order_loop():
    # L = K / (s (s + 1)^2): phase -180 deg at w = 1 rad/s where |L| = K/2, so GM = 20 log10(2/K).
    K = 0.5
    s = 2j * math.pi * F
    m = fr.margins(F, K / (s * (s + 1) ** 2))
    assert m.phase_crossover == pytest.approx(1 / (2 * math.pi), rel=1e-3)
    assert m.gain_margin == pytest.approx(20 * math.log10(2 / K), abs=0.02)
    assert 0 < m.phase_margin < 90 and m.peak_sensitivity > 1


def test_default_pid_loop_has_the_robustness_it_was_tuned_for():
    """pid.py's defaults were chosen under |S| <= 2 with the half-sample hold delay."""
    cfg = config.load()
    c = cfg.axis.linear()
    _, res = fr.report(c, {"pid": cfg.controller.pid, "dsc": cfg.controller.dsc}, cfg.loop.period)
    assert 1.7 < res["pid"].peak_sensitivity <= 2.05
    assert res["pid"].phase_margin > 30 and res["pid"].gain_margin > 6
    assert res["dsc"].crossover > res["pid"].crossover  # DSC's higher bandwidth (paper Fig. 3)


def test_dsc_linearisation_predicts_the_simulated_loop():
    """Ideal feedback on the linear plant: DSC is linear, so the sensitivity S = 1/(1 + L) must
    predict how a force disturbance at 3 Hz shows up in the position (x = -S G_F Fw)."""
    cfg = config.load(overrides=["simulator.plant=linear", "simulator.sensor.noise=0", "simulator.sensor.resolution=0"])
    from pneuservo import sim

    f0 = 3.0
    run = sim.run(cfg, sim.Scenario(controller="dsc", plant="linear", feedback="ideal", trajectory="const:value=0",
                                    disturbance=f"sine:amplitude=1,frequency={f0}", duration=4.0))
    d = run.data
    keep = d["t"] >= 1.0  # whole periods after the transient
    t, x = d["t"][keep], d["x_true"][keep]
    measured = 2 * abs(np.mean(x * np.exp(-2j * math.pi * f0 * t)))
    c = cfg.axis.linear()
    f = np.array([f0])
    L = fr.loops(c, {"dsc": cfg.controller.dsc}, cfg.loop.period, f)["dsc"]
    G_F = c.K2 / c.K1 * fr.plant_response(c, f)
    predicted = abs(G_F / (1 + L))[0]
    assert measured == pytest.approx(predicted, rel=0.05)


def test_etfe_matches_the_plant_in_the_excited_band():
    cfg = config.load(overrides=["simulator.plant=linear"])
    run = record(cfg, Excitation(duration=8.0), noise=5e-6)
    data = fr.etfe(idm.from_columns(run.data, "sim"))
    assert data.method.startswith("P_rx")
    band = data.coherence > 0.8
    assert band.sum() > 20 and data.f[band].max() <= 25.5
    model = fr.plant_response(cfg.axis.linear(), data.f[band])
    err_db = np.abs(20 * np.log10(np.abs(data.G[band] / model)))
    assert np.median(err_db) < 0.5


def test_bode_cli_writes_png_and_text(tmp_path, capsys):
    png = tmp_path / "bode.png"
    assert cli(["bode", "--png", str(png)]) == 0
    out = capsys.readouterr().out
    assert "phase margin" in out and "bandwidth" in out
    assert png.stat().st_size > 10_000
    assert "pid: crossover" in png.with_suffix(".txt").read_text()
