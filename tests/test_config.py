"""Config loading: valid files load into typed objects, malformed ones get one clear line."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from pneuservo import config
from pneuservo.cli.main import main
from pneuservo.errors import ConfigError

REPO = Path(__file__).resolve().parent.parent

# (name, YAML text, text the one-line error must contain)
MALFORMED = [
    ("unknown-section", "controler: {kind: dsc}\n", "controler: unknown key (did you mean 'controller'?)"),
    ("misspelt-nested", "axis:\n  cylinder: {bor: 0.03}\n",
     "axis.cylinder.bor: unknown key (did you mean 'bore'?)"),
    ("negative-mass", "axis:\n  cylinder: {mass: -1}\n", "axis.cylinder.mass: must be > 0"),
    ("rod-bigger-than-bore", "axis:\n  cylinder: {bore: 0.02, rod: 0.025}\n",
     "axis.cylinder.rod: rod diameter"),
    ("zero-stroke", "simulator:\n  nonlinear:\n    cylinder: {stroke: 0}\n", "simulator.nonlinear.cylinder.stroke: must be > 0"),
    ("tau-below-two-periods", "controller:\n  dsc: {tau2: 0.0015}\n", "controller.dsc.tau2: filter time constant"),
    ("gain-not-a-number", "controller:\n  dsc: {k1: fast}\n", "controller.dsc.k1: must be a number, got 'fast'"),
    ("gain-is-bool", "controller:\n  mdsc: {k3: true}\n", "controller.mdsc.k3: must be a number, got True"),
    ("gain-is-nan", "controller:\n  dsc: {k2: .nan}\n", "controller.dsc.k2: must be finite"),
    ("unknown-controller", "controller: {kind: dcs}\n", "controller.kind: must be one of pid, dsc, mdsc, ffopid, got 'dcs' (did you mean 'dsc'?)"),
    ("old-plant-model", "plant_model:\n  coefficients: {A: 1e-4, B: 1e-2, C: 0.6, K1: 9e-6, K2: 5e-3}\n",
     "plant_model: moved to axis"),
    ("old-estimator-friction", "estimator:\n  pressure: {coulomb: 16}\n", "estimator.pressure.coulomb: moved to axis.coulomb"),
    ("negative-coefficient", "axis:\n  coefficients: {A: -1e-4, B: 1e-2, C: 0.6, K1: 9e-6, K2: 5e-3}\n",
     "axis.coefficients.A: must be > 0"),
    ("missing-coefficient", "axis:\n  coefficients: {A: 1e-4, B: 1e-2, C: 0.6, K2: 5e-3}\n",
     "axis.coefficients.K1: missing required key"),
    ("axis-friction", "axis: {coulomb: 20, breakaway: 12}\n", "axis.breakaway: breakaway force 12.0 N must be >= coulomb"),
    ("yaml-syntax", "controller: {kind: dsc\n", "invalid YAML"),
    ("top-level-list", "- controller\n", "top level must be a mapping"),
    ("section-not-mapping", "controller: 3\n", "controller: must be a mapping, got int"),
    ("zero-period", "loop: {period: 0}\n", "loop.period: must be >= 0.0001"),
    ("positive-u-min", "controller:\n  limits: {u_min: 1000}\n", "controller.limits.u_min: must be <= 0"),
    ("regulator-calibration", "rig:\n  regulator: {v_min: 5, v_max: 5}\n", "rig.regulator.v_max: must be greater than v_min"),
    ("beta-range", "controller:\n  mdsc: {beta_range: [2.0, 1.0]}\n", "controller.mdsc.beta_range: must be 0 < min < max"),
    ("delay-not-integer", "simulator:\n  sensor: {delay: 1.5}\n", "simulator.sensor.delay: must be an integer"),
    ("unknown-plant", "simulator: {plant: hybrid}\n", "simulator.plant: must be one of linear, nonlinear"),
    ("negative-viscous", "axis: {K_v: -3}\n", "axis.K_v: must be >= 0"),
    ("s-range-inverted", "estimator:\n  pressure: {s_range: [4, 0.25]}\n",
     "estimator.pressure.s_range: must be min < 1 < max"),
    ("q-s-unbounded", "estimator:\n  pressure: {q_s: 1.0e9}\n", "estimator.pressure.q_s: must be <= 1"),
    ("s-range-without-1", "estimator:\n  pressure: {s_range: [1.5, 4]}\n",
     "estimator.pressure.s_range: must be min < 1 < max"),
]


@pytest.mark.parametrize("name,text,expected", MALFORMED, ids=[c[0] for c in MALFORMED])
def test_malformed_config_is_refused_in_one_line(tmp_path, capsys, name, text, expected):
    path = tmp_path / f"{name}.yaml"
    path.write_text(text)
    rc = main(["check-config", str(path)])
    err = capsys.readouterr().err
    assert rc != 0
    assert err.count("\n") == 1, err
    assert str(path) in err
    assert expected in err
    assert "Traceback" not in err


def test_at_least_fifteen_malformed_cases():
    assert len(MALFORMED) >= 15


def test_missing_file_and_bad_override(tmp_path, capsys):
    assert main(["check-config", str(tmp_path / "nope.yaml")]) == 2
    assert "cannot read" in capsys.readouterr().err
    assert main(["check-config", "--set", "controller.kind"]) == 2
    assert "--set controller.kind: expected key.path=value" in capsys.readouterr().err
    assert main(["check-config", "--set", "controller.dsc.k1=-5"]) == 2
    assert "(with --set): controller.dsc.k1: must be > 0" in capsys.readouterr().err


@pytest.mark.parametrize("kind", ["fifo", "latin1", "device", "directory"])
def test_a_config_that_is_not_a_regular_utf8_file_is_refused_unread(tmp_path, capsys, kind):
    """A FIFO would block the read (in the daemon's service: every client, `ctl disable`
    included, until somebody writes it); Latin-1 bytes were a traceback."""
    path = {"fifo": tmp_path / "fifo.yaml", "latin1": tmp_path / "latin1.yaml", "device": Path("/dev/zero"),
            "directory": tmp_path}[kind]
    if kind == "fifo":
        os.mkfifo(path)
    elif kind == "latin1":
        path.write_bytes(b"safety: {x_min: 0.01}\n\xe9\n")
    assert main(["check-config", str(path)]) == 2
    err = capsys.readouterr().err
    why = {"fifo": "it is a FIFO: only a regular file is read", "latin1": "not UTF-8 text",
           "device": "it is a character device: only a regular file is read",
           "directory": "it is a directory: only a regular file is read"}[kind]
    assert err == f"pneuservo check-config: {path}: cannot read: {why}\n"


def test_defaults_derive_the_worked_model():
    cfg = config.load()
    c = cfg.axis.linear()
    # control.md section 2's worked default.
    for name, value in dict(A=1.087e-4, B=9.44e-3, C=0.672, K1=8.83e-6, K2=5.09e-3).items():
        assert getattr(c, name) == pytest.approx(value, rel=2e-3), name
    assert c.natural_frequency / (2 * 3.141592653589793) == pytest.approx(12.5, abs=0.1)
    assert c.damping == pytest.approx(0.55, abs=0.01)


def test_paper_config_and_overrides():
    cfg = config.load(REPO / "configs" / "paper.yaml", ["controller.dsc.k1=1.5e2", "simulator.seed=3"])
    assert cfg.simulator.plant == "linear"
    assert cfg.controller.dsc.k1 == 150.0
    assert cfg.simulator.seed == 3
    assert cfg.axis.coefficients is not None


def test_override_never_half_applies():
    with pytest.raises(ConfigError):
        config.load(None, ["controller.dsc.k1=200", "controller.dsc.k2=oops"])
    assert config.load().controller.dsc.k1 != 200  # the file is untouched, defaults intact


def test_check_config_cli_prints_model_and_conditions():
    out = subprocess.run([sys.executable, "-m", "pneuservo.cli.main", "check-config"], capture_output=True,
                         text=True, check=True).stdout
    assert "A  = 0.0001087" in out
    assert "natural frequency" in out and "velocity gain" in out
    assert "Lyapunov sufficient conditions (DSC, eqs 38-39)" in out
    assert "Lyapunov sufficient conditions (MDSC, eqs 47-48, mu = 1)" in out


def test_an_unprintable_unknown_key_still_gives_one_line(tmp_path, capsys):
    path = tmp_path / "odd.yaml"
    path.write_text('controller:\n  "k\\nx": 1\n')
    assert main(["check-config", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "controller.'k\\nx': unknown key" in err
