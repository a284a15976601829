"""The axis model apart from the simulated truth: the controller's side reads ``axis`` only."""

from __future__ import annotations

import ast
import dataclasses
from pathlib import Path

import numpy as np
import pytest

from pneuservo import config
from pneuservo.axis import AxisModel, AxisPhysics
from pneuservo.batch.controllers import make_batch_controller
from pneuservo.batch.estimators import make_batch_estimator
from pneuservo.cli.main import main as cli
from pneuservo.config.schema import Config
from pneuservo.control import REGISTRY, make_controller
from pneuservo.daemon.drive import Drive
from pneuservo.errors import ConfigError
from pneuservo.estimator import ESTIMATORS, make_estimator
from pneuservo.plant import make_plant
from pneuservo.plant.nonlinear import NonlinearParams
from pneuservo.sim import replace_path

ROOT = Path(__file__).resolve().parent.parent / "pneuservo"
# Everything built from the config on the controller's side of the loop.
CONTROLLER_SIDE = [*sorted((ROOT / "control").glob("*.py")), ROOT / "estimator.py", ROOT / "axis.py", ROOT / "fallback.py",
                   ROOT / "batch" / "controllers.py", ROOT / "batch" / "estimators.py",
                   ROOT / "daemon" / "drive.py", ROOT / "commission" / "tune.py"]


def state(obj) -> dict:
    """An object's attributes, numpy arrays and tuples made comparable."""
    out = {}
    for k, v in vars(obj).items():
        if isinstance(v, np.ndarray):
            v = ("array", v.shape, v.tobytes())
        elif hasattr(v, "__dict__") and not isinstance(v, type):
            v = state(v)
        out[k] = v
    return out


def with_kind(cfg: Config, kind: str) -> Config:
    return replace_path(cfg, "estimator.kind", kind)


def test_truth_and_model_share_the_physical_keys_and_defaults():
    names = [f.name for f in dataclasses.fields(AxisPhysics)]
    truth, model = NonlinearParams(), AxisModel()
    for name in names:
        assert getattr(truth, name) == getattr(model, name), name
    assert set(names) <= {f.name for f in dataclasses.fields(NonlinearParams)}
    # The model's noise keys are the simulated sensor's, with the same defaults.
    cfg = Config()
    for f in dataclasses.fields(cfg.axis.sensor):
        assert getattr(cfg.axis.sensor, f.name) == getattr(cfg.simulator.sensor, f.name), f.name


def test_changing_the_simulated_rig_changes_the_truth_only():
    base = config.load()
    truth = base
    for path, factor in (("mass", 2.0), ("dead_volume_1", 2.0), ("dead_volume_2", 2.0)):
        truth = replace_path(truth, f"simulator.nonlinear.cylinder.{path}",
                             factor * getattr(base.simulator.nonlinear.cylinder, path))
    for path, value in (("coulomb", 16.0), ("breakaway", 24.0), ("K_v", 80.0), ("p_supply", 5.6e5),
                        ("regulator_tau", 0.06)):
        truth = replace_path(truth, f"simulator.nonlinear.{path}", value)
    truth = replace_path(truth, "simulator.sensor", dataclasses.replace(
        base.simulator.sensor, noise=1e-5, resolution=1e-6, pressure_offset=5000.0, pressure_gain=1.03))
    for kind in ESTIMATORS:
        assert state(make_estimator(with_kind(truth, kind))) == state(make_estimator(with_kind(base, kind))), kind
    for kind in REGISTRY:
        assert state(make_controller(truth, kind)) == state(make_controller(base, kind)), kind
    assert state(Drive(truth, 1e-3).estimator) == state(Drive(base, 1e-3).estimator)
    # ... while the simulated plant is another one.
    assert make_plant(truth).p.cylinder.mass == 2 * make_plant(base).p.cylinder.mass


def test_changing_the_axis_model_changes_the_controller_and_not_the_truth():
    base = config.load()
    heavy = replace_path(base, "axis.cylinder.mass", 2.0)
    assert heavy.axis.linear().A == pytest.approx(2 * base.axis.linear().A)
    assert make_controller(heavy, "dsc")._beta0 == pytest.approx(2 * make_controller(base, "dsc")._beta0)
    assert make_estimator(heavy).S1m == pytest.approx(make_estimator(base).S1m / 2)
    assert make_plant(heavy).p == make_plant(base).p


class Poison:
    """A simulator section that fails any read: the controller's side must never touch it."""

    def __getattr__(self, name):
        raise AssertionError(f"the controller's side read simulator.{name}")


def test_nothing_on_the_controller_side_reads_the_simulator():
    cfg = dataclasses.replace(config.load(), simulator=Poison())
    for kind in ESTIMATORS:
        make_estimator(with_kind(cfg, kind))
    for kind in REGISTRY:
        make_controller(cfg, kind)
    drive = Drive(cfg, 1e-3)
    assert drive.estimator.kind == "pressure"
    coeffs = [cfg.axis.linear()] * 2
    for kind in ("pid", "dsc", "mdsc"):
        make_batch_controller(kind, coeffs, [cfg.controller.gains(kind)] * 2, [cfg.controller.limits] * 2, 1e-3)
    for kind in ("kalman", "pressure"):
        make_batch_estimator(kind, [make_estimator(with_kind(cfg, kind))] * 2)


def test_no_controller_side_module_names_the_simulator_section():
    """A static check beside the one above: no attribute access ``.simulator`` in those modules
    (tune may name simulator paths in strings: it plays trials on mismatched simulated plants)."""
    for path in CONTROLLER_SIDE:
        tree = ast.parse(path.read_text())
        reads = [n.lineno for n in ast.walk(tree) if isinstance(n, ast.Attribute) and n.attr == "simulator"]
        assert not reads, f"{path.relative_to(ROOT.parent)} reads .simulator at line(s) {reads}"


def test_the_static_check_can_fail(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("def f(cfg):\n    return cfg.simulator.nonlinear.mass\n")
    tree = ast.parse(bad.read_text())
    assert [n.lineno for n in ast.walk(tree) if isinstance(n, ast.Attribute) and n.attr == "simulator"] == [2]


# --- axis.file ------------------------------------------------------------------------------

def axis_file(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "identified.yaml"
    path.write_text(text)
    return path


def test_axis_file_fills_the_model_and_the_config_wins(tmp_path):
    axis_file(tmp_path, "axis:\n  coefficients: {A: 1.0e-4, B: 1.0e-2, C: 0.7, K1: 9.0e-6, K2: 5.0e-3}\n"
                        "  regulator_tau: 0.04\n  K_v: 30.0\n")
    cfg_path = tmp_path / "rig.yaml"
    cfg_path.write_text("axis: {file: identified.yaml, K_v: 45.0, cylinder: {mass: 1.5}}\n")
    cfg = config.load(cfg_path)
    assert cfg.axis.linear().C == 0.7 and cfg.axis.regulator_tau == 0.04
    assert cfg.axis.K_v == 45.0 and cfg.axis.cylinder.mass == 1.5 and cfg.axis.cylinder.bore == 0.032
    assert cfg.axis.file == str(tmp_path / "identified.yaml")
    # tune/bode --model read the same file over the config's axis model.
    assert config.loader.with_axis_file(config.load(), tmp_path / "identified.yaml").axis.linear().C == 0.7


@pytest.mark.parametrize("text,expected", [
    ("controller: {kind: dsc}\n", "must hold one section, axis"),
    ("axis: {file: other.yaml}\n", "axis.file: an axis file cannot name another"),
    ("axis: {coefficients: {A: 1.0e-4}}\n", "identified.yaml: axis.coefficients.B: missing required key"),
    ("axis: [1, 2]\n", "must hold one section, axis"),
])
def test_bad_axis_file_is_refused_in_one_line(tmp_path, capsys, text, expected):
    axis_file(tmp_path, text)
    cfg_path = tmp_path / "rig.yaml"
    cfg_path.write_text("axis: {file: identified.yaml}\n")
    assert cli(["check-config", str(cfg_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and expected in err and "Traceback" not in err


def test_missing_axis_file(tmp_path):
    cfg_path = tmp_path / "rig.yaml"
    cfg_path.write_text("axis: {file: nope.yaml}\n")
    with pytest.raises(ConfigError, match="nope.yaml: cannot read"):
        config.load(cfg_path)
