"""`pneuservo simulate` as a user runs it: CSV, PNG, metrics, and one-line refusals."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from pneuservo.cli.main import main
from pneuservo.metrics import compute


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pneuservo.cli.main", *args], capture_output=True, text=True)


def test_simulate_writes_csv_png_and_json(tmp_path):
    csv, png = tmp_path / "run.csv", tmp_path / "run.png"
    r = run_cli("simulate", "--controller", "dsc", "--plant", "linear", "--feedback", "ideal",
                "--trajectory", "sine:amplitude=0.1,frequency=5", "--disturbance", "sine:offset=5,amplitude=5,frequency=2.5",
                "--noise", "0.0001", "--duration", "1", "--out", str(csv), "--plot", str(png), "--json")
    assert r.returncode == 0, r.stderr
    m = json.loads(r.stdout)
    assert set(m) >= {"rms_error", "max_error", "overshoot", "settling_time", "steady_state_error", "effort",
                      "valve_switchings", "switchings_per_s"}
    header = csv.read_text().splitlines()[0].split(",")
    assert header[:4] == ["t", "x_ref", "x", "u"] and "valve" in header
    data = np.loadtxt(csv, delimiter=",", skiprows=1)
    assert data.shape[0] == 1001
    assert data[-1, 0] == pytest.approx(1.0)
    # The 5 Hz reference reaches its 10 cm amplitude and the piston follows it.
    assert np.max(data[:, 1]) == pytest.approx(0.1, rel=1e-3)
    assert np.max(np.abs(data[500:, 1] - data[500:, 2])) < 0.01
    assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize("args,expected", [
    (["--trajectory", "sine:amplitude=0.1,frequncy=5"], "frequncy"),
    (["--trajectory", "spiral:radius=1"], "spiral"),
    (["--disturbance", "sine:amplitude=x"], "amplitude"),
    (["--duration", "-1"], "--duration"),
    (["--noise", "1"], "--noise"),
    (["--set", "controller.dsc.k1=-1"], "controller.dsc.k1"),
])
def test_simulate_refuses_bad_input_in_one_line(capsys, tmp_path, args, expected):
    out = tmp_path / "never.csv"
    rc = main(["simulate", "--out", str(out), *args])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.count("\n") == 1 and expected in err and "Traceback" not in err
    assert not out.exists()


def test_step_metrics_on_a_known_response():
    t = np.arange(0, 1.0001, 0.001)
    x_ref = np.where(t >= 0.1, 0.05, 0.0)
    # First-order approach with a 10 % overshoot bump, settled well before the end.
    x = np.where(t >= 0.1, 0.05 * (1 - np.exp(-(t - 0.1) / 0.02)), 0.0)
    x = x + np.where((t > 0.2) & (t < 0.3), 0.005 * np.sin(np.pi * (t - 0.2) / 0.1), 0.0)
    m = compute(t, x_ref, x, np.zeros_like(t))
    assert m.overshoot == pytest.approx(0.1, rel=0.02)
    assert 0.15 < m.settling_time < 0.2  # the bump leaves the 2 % band until just before t = 0.3
    assert m.steady_state_error < 1e-9
    assert m.valve_switchings == 0
