"""Closed-loop identification: known linear plants recovered, the nonlinear plant's limits shown."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import yaml
from scipy import signal

from pneuservo import config, trajectory
from pneuservo.cli.main import main as cli
from pneuservo.commission import frequency as fr
from pneuservo.commission import identify as idm
from pneuservo.commission.excitation import Excitation, record
from pneuservo.config.typed import build
from pneuservo.errors import CommandError
from pneuservo.plant.linearize import linearise

TRUE = dict(K1=0.7, B=1.4, C=0.8)  # the plant against the prior model the controller runs on


def mismatched(**extra: float):
    sets = ["simulator.plant=linear"] + [f"simulator.linear.mismatch.{k}={v}" for k, v in {**TRUE, **extra}.items()]
    return config.load(overrides=sets)


def ratios(c) -> np.ndarray:
    return np.array([c.K1 / c.A, c.B / c.A, c.C / c.A])


@pytest.fixture(scope="module")
def linear_run():
    cfg = mismatched()
    run = record(cfg, Excitation(duration=10.0), noise=5e-6, seed=3)
    return cfg, run


def test_linear_plant_ratios_within_5_percent(linear_run):
    cfg, run = linear_run
    prior = cfg.axis.linear()
    truth = prior.scaled(**TRUE)
    fit = idm.identify(idm.from_columns(run.data, "sim"), prior)
    err = ratios(fit.coefficients) / ratios(truth) - 1.0
    assert np.all(np.abs(err) < 0.05), err
    # The prior was 30-40 % off: the fit did not just return its start value.
    assert np.all(np.abs(ratios(prior) / ratios(truth) - 1.0) > 0.2)
    assert fit.nrmse_holdout < 0.01
    assert fit.whiteness.p_value > 0.001
    assert 4e-6 < fit.sigma < 8e-6  # 5 um noise plus the 10 um quantisation
    assert all(v < 0.05 for v in fit.rel_std.values())
    assert fit.kap is None and fit.coefficients.K2 == prior.K2
    assert any("K2 not identifiable" in n for n in fit.notes)


def test_known_force_makes_K2_identifiable():
    cfg = mismatched(K2=1.5)
    exc = Excitation(duration=8.0, disturbance="sine:amplitude=10,frequency=1.3,offset=5")
    run = record(cfg, exc, noise=5e-6, seed=1)
    prior = cfg.axis.linear()
    fit = idm.identify(idm.from_columns(run.data, "sim"), prior)
    assert fit.kap is not None
    assert fit.coefficients.K2 / (prior.K2 * 1.5) == pytest.approx(1.0, abs=0.1)
    assert fit.coefficients.K1 / (prior.K1 * 0.7) == pytest.approx(1.0, abs=0.05)


def test_discretise_matches_the_state_space_zoh():
    """Against a state-space ZOH simulation (no transfer-function round trip)."""
    for tau in (0.0, 0.03):
        num, den = idm.discretise(0.08, 86.0, 6184.0, 1e-3, tau)
        den_c = np.polymul([tau, 1.0], [1.0, 86.0, 6184.0, 0.0]) if tau else [1.0, 86.0, 6184.0, 0.0]
        ss = signal.tf2ss([0.08], den_c)
        Ad, Bd, Cd, Dd, _ = signal.cont2discrete(ss, 1e-3, method="zoh")
        u = np.sin(np.arange(600) * 0.05)
        _, y_ss, _ = signal.dlsim((Ad, Bd, Cd, Dd, 1e-3), u)
        y_tf = signal.lfilter(num, den, u)
        assert np.max(np.abs(y_tf - y_ss[:, 0])) < 1e-7 * np.max(np.abs(y_ss))


def test_csv_roundtrip_and_refusals(tmp_path, linear_run):
    _, run = linear_run
    path = tmp_path / "rec.csv"
    cols = ("t", "x_ref", "x", "u")
    np.savetxt(path, np.column_stack([run.data[c] for c in cols]), delimiter=",", header=",".join(cols),
               comments="")
    rec = idm.load_recording(str(path))
    assert rec.x.size == run.data["x"].size and rec.Fw is None
    assert np.allclose(rec.u, run.data["u"])
    bad = tmp_path / "bad.csv"
    bad.write_text("t,x\n0,0\n0.001,0\n")
    with pytest.raises(ValueError, match="missing column"):
        idm.load_recording(str(bad))
    with pytest.raises(ValueError, match="u is constant"):
        idm.identify(idm.Recording(rec.t, np.zeros_like(rec.u), rec.x), config.load().axis.linear())


def test_multisine_derivatives_peak_and_stroke():
    m = trajectory.parse(Excitation(amplitude=0.03).spec())
    t = np.arange(0.0, 10.0, 1e-3)
    xs = np.array([m.sample(ti).x for ti in t])
    assert np.max(np.abs(xs)) == pytest.approx(0.03, rel=0.02)
    assert xs[0] == 0.0 and abs(xs[-1]) < 1e-6  # faded in and out
    h = 1e-6
    for ti in (0.1, 3.3, 9.9):
        r, lo, hi = m.sample(ti), m.sample(ti - h), m.sample(ti + h)
        assert (hi.x - lo.x) / (2 * h) == pytest.approx(r.v, rel=1e-4, abs=1e-6)
        assert (hi.a - lo.a) / (2 * h) == pytest.approx(r.j, rel=1e-4, abs=1e-3)
    with pytest.raises(CommandError, match="exceeds"):
        Excitation(amplitude=0.14).check_stroke(0.3)


def test_cli_writes_an_axis_file_that_fills_the_axis_model(tmp_path, capsys):
    out = tmp_path / "model.yaml"
    rc = cli(["identify", "--set", "simulator.linear.mismatch.K1=0.8", "--simulate", "linear", "--duration", "4",
              "--noise", "5e-6", "--out", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "NRMSE" in text and "Ljung-Box" in text and "phase margin" in text
    assert set(yaml.safe_load(out.read_text())) == {"axis"}
    rig = tmp_path / "rig.yaml"
    rig.write_text(f"axis: {{file: {out.name}, K_v: 41.0}}\n")  # relative to the config file
    cfg = config.load(rig)
    prior = config.load().axis.linear()
    assert cfg.axis.linear().K1 / (0.8 * prior.K1) == pytest.approx(1.0, abs=0.05)
    assert cfg.axis.K_v == 41.0 and cfg.axis.file == str(out)
    assert cli(["check-config", str(rig)]) == 0
    assert f"filled from {out}" in capsys.readouterr().out


def test_nonlinear_small_signal_ratios_depend_on_velocity():
    """Why no single linear fit can match the v0 = 2 m/s linearisation within 15 %: the plant's
    own small-signal ratios move several-fold over the velocities an in-stroke excitation crosses."""
    params = config.load().simulator.nonlinear
    slow, fast = (ratios(linearise(params, v0).coefficients) for v0 in (1.0, 2.0))
    assert np.all(slow / fast > 1.4)


def test_rig_excitation_run_through_the_daemon_loop(tmp_path, capsys):
    """--rig plays the profile on the configured rig (here the in-process sim, simulated time)
    and identifies from the daemon's own recording."""
    rec = tmp_path / "exc.npy"
    assert cli(["identify", "--rig", "--no-realtime", "--duration", "2", "--record", str(rec)]) == 0
    assert "NRMSE" in capsys.readouterr().out
    loaded = idm.load_recording(str(rec))
    assert loaded.x.size > 1800 and np.ptp(loaded.x_ref) > 0.02
    assert cli(["identify", "--write-profile", str(tmp_path / "p.csv"), "--amplitude", "0.2"]) == 2


def test_frequency_method_recovers_the_linear_plant():
    cfg = mismatched()
    run = record(cfg, Excitation(duration=10.0), noise=5e-6)
    prior = cfg.axis.linear()
    fit = fr.identify_frequency(idm.from_columns(run.data, "sim"), prior, lag=False)
    err = ratios(fit.coefficients) / ratios(prior.scaled(**TRUE)) - 1.0
    assert np.all(np.abs(err) < 0.05), err  # ~1 %: exp(-s dt/2) stands in for the ZOH


def test_nonlinear_plant_recovers_its_mid_stroke_linearisation_within_15_percent():
    """At the largest excursion the stroke allows (the fast-stroke regime the v0 = 2 m/s
    linearisation describes), the frequency-domain fit with an actuator lag lands within 15 %
    (measured K1/A +2 %, B/A +10 %, C/A -4 %). The excitation runs without the valve rule's
    hysteresis and hold (pneuservo.commission.excitation.LINEAR_VALVE): with a 25 kPa band
    the same fit was 34-46 % off."""
    cfg = config.load()
    run = record(cfg, Excitation(amplitude=0.12, duration=10.0), plant="nonlinear", noise=5e-6)
    fit = fr.identify_frequency(idm.from_columns(run.data, "sim"), cfg.axis.linear())
    target = ratios(linearise(cfg.simulator.nonlinear).coefficients)
    err = ratios(fit.coefficients) / target - 1.0
    assert np.all(np.abs(err) < 0.15), err
    assert 0.0 < fit.tau_r < 0.05
    # The time-domain fit on the same record does not get there (module docstring, docs/commissioning.md).
    td = idm.identify(idm.from_columns(run.data, "sim"), cfg.axis.linear())
    assert np.max(np.abs(ratios(td.coefficients) / target - 1.0)) > 0.15


def test_a_faulted_rig_run_exits_2_and_writes_nothing(tmp_path, capsys):
    rec, out = tmp_path / "exc.npy", tmp_path / "model.yaml"
    # a following-error limit the excitation cannot hold: the run faults (302) part way
    code = cli(["identify", "--rig", "--no-realtime", "--duration", "2", "--record", str(rec), "--out", str(out),
                "--set", "safety.following_error=0.0005", "--set", "safety.following_time=0"])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("pneuservo identify: the excitation run faulted, nothing written: fault 302")
    assert not out.exists() and not rec.exists() and list(tmp_path.iterdir()) == []


def test_a_degenerate_fit_is_named(linear_run):
    cfg, run = linear_run
    fit = idm.identify(idm.from_columns(run.data, "linear"), cfg.axis.linear(), 0.3, 2.0)
    assert idm.degenerate(fit) == ""
    bad = dataclasses.replace(fit, b=5.5e-20, rel_std={**fit.rel_std, "B/A": math.inf})
    assert idm.degenerate(bad) == "B/A = 5.5e-20 +- inf %: the data do not determine it"
    assert "K1/A = -1 is not a finite positive value" == idm.degenerate(dataclasses.replace(fit, lam=-1.0))
    poor = dataclasses.replace(fit, rel_std={**fit.rel_std, "B/A": 2.4})  # poor, reported, not refused
    assert idm.degenerate(poor) == ""
