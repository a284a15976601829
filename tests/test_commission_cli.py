"""`pneuservo commission` end to end on the in-process emulated DSP, in simulated time, on a
truth that differs from the axis model the controller believes (issue 14's mismatched rig)."""

from __future__ import annotations

import json
import math

import pytest
import yaml

from pneuservo.cli.main import main

G = 9.80665
MASS = 1.5
LOAD = 10.0  # N against extension: gravity on an inclined axis, -m g sin(alpha)
TRUTH = [
    f"simulator.nonlinear.cylinder.mass={MASS}",
    "simulator.nonlinear.coulomb=12.8",
    "simulator.nonlinear.breakaway=19.2",
    "simulator.nonlinear.K_v=28.0",
    "simulator.nonlinear.regulator_tau=0.045",
    f"simulator.nonlinear.alpha={math.asin(-LOAD / (MASS * G))!r}",
    "simulator.sensor.noise=1e-5",
    "simulator.sensor.pressure_noise=1000",
]


def _args(out, *extra):
    # Its own command socket: another daemon on the machine may hold the default one.
    argv = ["commission", "--out", str(out), "--no-realtime", "--set", f"daemon.socket={out}/commission.sock"]
    for s in TRUTH:
        argv += ["--set", s]
    return argv + list(extra)


@pytest.fixture(scope="module")
def commissioned(tmp_path_factory):
    out = tmp_path_factory.mktemp("commission")
    code = main(_args(out))
    return code, out


@pytest.mark.slow
def test_the_identified_axis_model_is_within_the_floors(commissioned):
    code, out = commissioned
    assert code == 0
    axis = yaml.safe_load((out / "axis.yaml").read_text())["axis"]
    assert axis["cylinder"]["mass"] == pytest.approx(MASS, rel=0.10)
    assert axis["K_v"] == pytest.approx(28.0, rel=0.10)
    assert axis["coulomb"] == pytest.approx(12.8, rel=0.10)
    assert axis["regulator_tau"] == pytest.approx(0.045, rel=0.20)
    doc = json.loads((out / "report.json").read_text())
    assert doc["accepted"] and doc["refusals"] == []
    assert doc["estimates"]["load"]["value"] == pytest.approx(LOAD, abs=1.0)
    assert (out / "report.md").read_text().startswith("# Commissioning fit report")
    assert (out / "fit.png").stat().st_size > 10_000
    verdict = doc["robustness"]
    assert {"configured_rig", "model", "mass_x0.7", "friction_x1.3"} <= set(verdict)
    assert "## Robustness verdict" in (out / "report.md").read_text()
    # The proof ran on the identified model (not the configured prior) with the written gains.
    assert doc["proved_with"]["axis"]["mass"] == axis["cylinder"]["mass"]
    assert doc["proved_with"]["axis"]["breakaway"] == axis["breakaway"]


@pytest.mark.slow
def test_the_gains_are_tuned_on_the_model_and_written_for_the_daemon(commissioned):
    from pneuservo import config as config_mod
    from pneuservo.config.loader import with_axis_file

    code, out = commissioned
    section = yaml.safe_load((out / "controller.yaml").read_text())
    assert set(section) == {"controller"} and section["controller"]["kind"] == "mdsc"
    doc = json.loads((out / "report.json").read_text())
    g = doc["gains"]
    assert section["controller"]["mdsc"] == g["chosen"] == doc["proved_with"]["gains"]
    assert g["candidates"] > 1
    def rank(c):
        return c["failed"], math.inf if c["score"] is None else c["score"]

    if "tuned" in g:  # tuned only when it ranks lower on the model than the configured gains
        assert rank(g["tuned"]) < rank(g["configured"])
    sets = [f"controller.mdsc.{k}={v}" for k, v in g["chosen"].items()]
    cfg = with_axis_file(config_mod.load(None, [*TRUTH, *sets]), out / "axis.yaml")
    assert cfg.controller.mdsc.k1 == g["chosen"]["k1"]
    assert "## Gains" in (out / "report.md").read_text()


@pytest.mark.slow
def test_the_excitation_stays_inside_the_soft_end_positions(commissioned):
    import numpy as np

    _, out = commissioned
    data = np.load(out / "run.npy")
    on = data["state"] == data["state"][-1000]  # enabled (the run ends enabled, then disables)
    # The reference keeps the margin (0.02 m inside the soft end positions 0.005 and 0.295 m); the
    # piston, under the PID's following error on the fast moves, stays inside the end positions.
    assert 0.025 - 1e-9 <= data["x_ref"][on].min() and data["x_ref"][on].max() <= 0.275 + 1e-9
    assert 0.005 < data["x"].min() and data["x"].max() < 0.295
    assert not np.any(data["fault"] != 0)


@pytest.mark.slow
def test_the_same_recording_gives_the_same_model(commissioned, tmp_path):
    _, out = commissioned
    code = main(["commission", "--out", str(tmp_path), "--recording", str(out / "run.npy"), "--no-tune", "--no-prove"])
    assert code == 0
    a = yaml.safe_load((out / "axis.yaml").read_text())
    b = yaml.safe_load((tmp_path / "axis.yaml").read_text())
    assert a["axis"] == b["axis"]
    from pneuservo import config as config_mod

    kept = yaml.safe_load((tmp_path / "controller.yaml").read_text())["controller"]["mdsc"]
    mdsc = config_mod.load(None).controller.mdsc  # --no-tune writes the configured gains
    assert kept == {k: getattr(mdsc, k) for k in ("k1", "k2", "k3")}


@pytest.mark.slow
def test_a_fault_mid_run_writes_no_model(tmp_path, capsys):
    (tmp_path / "axis.yaml").write_text("axis: {}\n")  # an earlier model must not survive a refused run
    (tmp_path / "controller.yaml").write_text("controller: {}\n")
    # A following-error limit the excitation's fast moves exceed: the supervisor faults mid-run.
    code = main(_args(tmp_path, "--set", "safety.following_error=0.002"))
    assert code == 2
    assert not (tmp_path / "axis.yaml").exists() and not (tmp_path / "controller.yaml").exists()
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("pneuservo commission: the run faulted at t = ")
    assert err[0].endswith("no model written")


def test_a_recording_that_is_not_one_is_refused_in_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.npy"
    bad.write_bytes(b"not numpy")
    code = main(["commission", "--out", str(tmp_path / "o"), "--recording", str(bad)])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(bad) in err[0]


def test_the_gain_grid_starts_with_the_configured_gains_and_keeps_to_the_stability_conditions():
    import dataclasses

    from pneuservo import config as config_mod
    from pneuservo.commission import gains
    from pneuservo.model import unstable

    cfg = config_mod.load(None)
    mdsc, dt = cfg.controller.mdsc, cfg.loop.period
    grid = gains.candidates(mdsc, dt)
    assert grid[0] == {"k1": mdsc.k1, "k2": mdsc.k2, "k3": mdsc.k3}
    assert len(grid) == len({tuple(g.values()) for g in grid})
    # k3 x1.4 with D_max/eps on top breaks (k3 + D_max/eps) dt < 1 for a large enough D_max
    wide = dataclasses.replace(mdsc, D_max=800.0 * mdsc.eps)
    kept = gains.candidates(wide, dt)
    assert all(not unstable("mdsc", dataclasses.replace(wide, **g), dt) for g in kept)
    assert len(kept) < len(gains.FACTORS) ** 3
