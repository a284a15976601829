"""`pneuservo plot` on a recording the telemetry Writer produced from a closed-loop run."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hal.devices import Regulator, Valve
from pneuservo import config as config_mod
from pneuservo import sim
from pneuservo.cli.main import main
from pneuservo.daemon import telemetry as tel


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """One second of MDSC tracking a sine, pushed cycle by cycle through a ring into a rotating
    recording, as the loop and the service do (absolute positions: mid stroke + relative)."""
    cfg = config_mod.load(None, [])
    run = sim.run(cfg, sim.Scenario(trajectory="sine:amplitude=0.02,frequency=2", duration=1.0))
    d = run.data
    regulator, valve = Regulator(cfg.rig.regulator), Valve(cfg.rig.valve)
    x0 = 0.15
    path = tmp_path_factory.mktemp("rec") / "run.npy"
    ring = tel.Ring.create(2048)
    writer = tel.Writer(path, ring, rotate_bytes=400 * tel.RECORD.itemsize, fsync=False)
    overruns = 0
    try:
        for k in range(d["t"].size):
            u = float(d["u"][k])
            v = valve.select(u)
            late = k == 500  # one late cycle, for the timing panel
            overruns += late
            ring.push(d["t"][k], x0 + d["x_ref"][k], x0 + d["x"][k], x0 + d["x1_fb"][k], d["x2_fb"][k],
                      d["x3_fb"][k], u, regulator.voltage(valve.set_pressure(u, v)), float(v),
                      d["p1"][k], d["p2"][k], 2.0, 0.0, 1.5e-3 if late else 2e-5 + 1e-6 * math.sin(k),
                      4e-5, 1.1e-4, 3e-5, float(overruns), *[math.nan] * 7, 0.0)  # th1..D, s, valve_switchings
            if k % 300 == 0:
                writer.poll()
        writer.close()
    finally:
        ring.close()
        ring.unlink()
    return path, writer


def test_plot_draws_every_panel_of_a_rotated_recording(recording, tmp_path, capsys):
    path, writer = recording
    assert len(writer.paths) == 3 and writer.records == 1001 and writer.lost == 0
    out = tmp_path / "run.png"
    assert main(["plot", str(path), "--out", str(out)]) == 0
    assert capsys.readouterr().out.strip() == f"{out}: 1001 records, t 0.000..1.000 s, 0 lost"
    import matplotlib.image as mpimg

    img = mpimg.imread(out)
    assert img.shape[:2] == (1100, 900)
    assert img[..., :3].std() > 0.05  # drawn, not a blank canvas


def test_plot_defaults_next_to_the_file_and_selects_a_time_range(recording, capsys):
    path, _ = recording
    assert main(["plot", str(path), "--start", "0.25", "--end", "0.5"]) == 0
    assert capsys.readouterr().out.startswith(f"{path.with_suffix('.png')}: 251 records, t 0.250..0.500 s")
    assert path.with_suffix(".png").stat().st_size > 20_000


def test_plot_refuses_what_is_not_a_recording_in_one_line(recording, tmp_path, capsys):
    path, _ = recording
    junk = tmp_path / "junk.npy"
    np.save(junk, np.arange(10.0))
    assert main(["plot", str(junk)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("pneuservo plot:") and "not a pneuservo recording" in err and "\n" not in err
    assert main(["plot", str(tmp_path / "missing.npy")]) == 2
    assert "no such recording" in capsys.readouterr().err
    assert main(["plot", str(path), "--start", "5"]) == 2
    assert "no records in the selected time range" in capsys.readouterr().err
