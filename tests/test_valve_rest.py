"""The valve at rest and on a sine, in closed loop on the nominal nonlinear plant (MDSC,
estimated states): the behaviour behind issue 10's valve floors. The figures are
`pneuservo paper`'s (floor claims); here only what must hold on every seed tried."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import numpy as np

from pneuservo import batch
from pneuservo.config.loader import load
from pneuservo.sim import Scenario

SEEDS = (0, 1)


def _run(trajectory: str, duration: float, noise: float | None, overrides=()):
    scen = [Scenario(controller="mdsc", plant="nonlinear", feedback="estimated", trajectory=trajectory,
                     duration=duration, noise=noise, seed=s, overrides=tuple(overrides)) for s in SEEDS]
    return batch.run(load(), scen, record=("x_ref", "x_true", "valve"))


def _switchings(res, t0: float) -> np.ndarray:
    v = res.data["valve"][res.t >= t0]
    return (np.abs(np.diff(v, axis=0)) > 0).sum(axis=0)


def test_at_rest_after_a_step_the_valve_stays_put_and_the_error_inside_a_tenth_of_a_mm():
    res = _run("step:height=0.05,time=0.1", 3.0, 1e-5)
    rest = res.t >= 1.0
    assert _switchings(res, 1.0).max() <= 2  # over 2 s: the floor is 1 a second
    err = np.abs(res.data["x_true"][rest] - res.data["x_ref"][rest])
    assert err.max() < 1e-4


def test_without_static_friction_in_the_axis_model_the_loop_relays_through_the_valve():
    # The estimate's fictitious acceleration of a stuck piston (PressureEstimator, stiction):
    # the valve switches tens of times a second with the hold off, though the piston stays still.
    res = _run("step:height=0.05,time=0.1", 2.0, 1e-5,
               (("axis.breakaway", 0.0), ("axis.coulomb", 0.0), ("rig.valve.hold_band", 0.0)))
    assert _switchings(res, 1.0).min() > 50


def test_on_a_1_hz_sine_the_valve_switches_about_twice_a_reversal_at_most():
    res = _run("sine:amplitude=0.05,frequency=1", 2.0, None)
    assert _switchings(res, 1.0).max() <= 10


def test_the_daemon_holds_the_valve_at_rest_after_a_step(tmp_path):
    """The same through `pneuservo run` (the daemon's loop, the in-process sim, simulated time):
    the run's summary and its recording, as a user reads them."""
    import subprocess

    from conftest import PNEUSERVO, REPO, finish, last_json
    from hal.messages import DspState
    from pneuservo.daemon.telemetry import load as load_recording

    sock = Path(tempfile.mkdtemp(prefix="psvr-", dir="/tmp")) / "s.sock"  # AF_UNIX paths are short
    proc = subprocess.Popen(PNEUSERVO + ["run", "--socket", str(sock), "--duration", "3", "--enable",
                                         "--trajectory", "step:height=0.05,time=0.1", "--no-realtime",
                                         "--set", f"telemetry.directory={tmp_path}", "--record", "run.npy"],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        rc, out, err = finish(proc, timeout=120)
    finally:
        shutil.rmtree(sock.parent, ignore_errors=True)
    assert rc == 0, err[-2000:]
    tracking = last_json(out)["tracking"]
    rec = load_recording(tmp_path / "run.npy")
    # 1.8 s at rest while the drive runs: the last sample is the stop, whose valve goes to the
    # safe side (B) wherever the law left it, which is no switching of the rule
    rest = rec[(rec["t"] >= rec["t"][0] + 1.2) & (rec["state"] == DspState.ACTIVE)]
    assert rest.size >= 1790
    assert np.count_nonzero(np.diff(rest["valve"])) <= 1
    assert np.abs(rest["x"] - rest["x_ref"]).max() < 2e-4  # measured 60 um, the reading's noise included
    assert tracking["valve_switches"] <= 60  # measured 22, the move's; the relay (control.md 1) made hundreds


def test_with_10_um_noise_D_hats_dead_zones_keep_the_sine_s_reversals_from_chattering():
    """docs/control.md 4.5-4.6: eq 46 as printed (delta_D = 0, the fixed layer eps) lets S3's noise
    hold D^ high, and the gain D^/eps carries the x3 error across the valve's band at each reversal
    (38 a second worst of seeds 0-7); the dead zones and the widening layer keep D^ off it (4).
    Same run, both forms, seeds 0-3, the sine's 2nd second."""
    from pneuservo import robustness as rb

    cfg = load()
    _, sine = rb.cases()
    noise = rb.scenario("position_noise")
    printed = load(None, ["controller.mdsc.delta_D=0", "controller.mdsc.lambda_D=1e6", "controller.mdsc.eta_D=2.5e-4",
                          "controller.mdsc.beta_dead_zone=false", "controller.mdsc.beta_speed=0"])
    per = {name: rb.run_case(c, [noise], sine, "mdsc", (0, 1, 2, 3))["position_noise"].metrics
           for name, c in (("printed", printed), ("shipped", cfg))}
    assert cfg.controller.mdsc.delta_D > 0.0 and cfg.controller.mdsc.lambda_D < 1e3
    p, s = per["printed"]["switchings_per_s"], per["shipped"]["switchings_per_s"]
    assert s.max() <= 10 and s.sum() <= 0.6 * p.sum(), (p, s)
    assert per["shipped"]["rms_error"].max() < 0.3e-3  # the nominal tracking floor holds
