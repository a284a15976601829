"""Motion inside the stroke: trajectories checked whole before they start, braking to a
margin inside the end positions, enable refused outside them. In-process rig, simulated time."""

from __future__ import annotations

import pytest

from hal.messages import DspState, InjectKind
from pneuservo.daemon.drive import DriveState
from pneuservo.daemon.reference import Extent
from pneuservo.daemon.supervisor import FaultCode
from pneuservo.errors import CommandError
from pneuservo.trajectory import parse
from test_drive import Bench, bench  # noqa: F401  (the fixture, shared)

F = FaultCode
S = DriveState


@pytest.mark.slow
def test_the_docs_chirp_runs_from_mid_stroke_without_a_fault(bench):
    b = bench().enabled()
    b.cmd("trajectory", spec="chirp:amplitude=0.02,f0=0.5,f1=5,duration=10")
    b.run(10500)
    assert b.drive.faults == [] and b.drive.state is S.ENABLED
    assert max(row[2] for row in b.log) < 0.15 + 0.0205  # never braked: the reference is the chirp's


@pytest.mark.parametrize("slope", [0.1, -0.1, 0.2])
def test_a_ramp_brakes_to_a_stop_inside_the_margin_and_never_faults(bench, slope):
    b = bench().enabled()
    b.cmd("trajectory", spec=f"ramp:slope={slope}")
    b.run(3000)
    c, d = b.cfg.safety, b.cfg.drive
    ref = b.drive.gen.ref
    assert ref.v == 0.0 and c.x_min + d.brake_margin <= ref.x <= c.x_max - d.brake_margin
    assert all(c.x_min <= row[2] <= c.x_max for row in b.log)  # the reference never reaches a limit
    assert all(c.x_min - 0.001 <= row[1] <= c.x_max + 0.001 for row in b.log)  # nor the piston
    assert [r.code for r in b.drive.faults] == [F.REFERENCE_CLIPPED] and b.drive.state is S.ENABLED


@pytest.mark.parametrize("spec,why", [
    ("sine:amplitude=0.2,frequency=1", "is outside the software end positions"),
    ("sine:amplitude=0.1,frequency=5", "over drive.v_limit 2 m/s"),
    ("sine:amplitude=0.01,frequency=25", "over drive.a_limit 200 m/s^2"),
    ("ramp:slope=3", "over drive.v_limit"),
    ("chirp:amplitude=0.02,f0=0.5,f1=5,duration=10,", ""),
    ("move:distance=0.2", "outside the software end positions"),  # from 0.15 m
])
def test_trajectories_are_checked_whole_before_they_start(bench, spec, why):
    b = bench().enabled()
    if not why:
        b.cmd("trajectory", spec=spec)
        assert b.drive.gen.mode.value == "trajectory"
        return
    with pytest.raises(CommandError) as exc:
        b.cmd("trajectory", spec=spec)
    msg = str(exc.value)
    assert msg.startswith("trajectory: ") and why in msg and "\n" not in msg
    assert b.drive.gen.mode.value == "hold"  # nothing changed
    b.run(100)
    assert abs(b.rig.sample.x - 0.15) < 1e-3 and b.drive.faults == []


def test_the_extent_is_found_between_samples_of_a_fast_sine():
    ext = Extent.of(parse("sine:amplitude=0.02,frequency=5"), 1e-3)
    assert ext.hi[0] == pytest.approx(0.02, rel=1e-3) and ext.lo[0] == pytest.approx(-0.02, rel=1e-3)
    assert ext.v[0] == pytest.approx(0.02 * 31.4159, rel=1e-3)
    assert Extent.of(parse("ramp:slope=0.1"), 1e-3).hi is None  # unbounded: braked, not refused


def test_move_over_the_axis_limits_is_refused(bench):
    b = bench().enabled()
    with pytest.raises(CommandError, match=r"^move: vmax 3 m/s, amax 2 m/s\^2: over the axis's drive.v_limit 2 m/s"):
        b.cmd("move", position=0.2, vmax=3.0)
    assert b.drive.gen.mode.value == "hold"


def test_enable_outside_the_end_positions_is_refused_and_inside_the_check_fires(bench):
    b = bench(safety__x_max=0.2)
    b.run(50)
    b.inject(InjectKind.STEP, magnitude=-150.0)  # pulls the rod out while disabled: valve safe
    b.run(800)
    x = b.rig.sample.x
    assert x > 0.2 + b.cfg.safety.x_margin and b.drive.faults == []  # disabled: no end-position fault
    with pytest.raises(CommandError) as exc:
        b.cmd("enable")
    assert str(exc.value).startswith("enable: refused: the piston at ") and "move it inside first" in str(exc.value)
    assert b.drive.state is S.DISABLED and b.dsp.state == DspState.SAFE
    b.inject(InjectKind.CLEAR)
    b.inject(InjectKind.STEP, magnitude=150.0)  # pushes it back in
    b.run(1000, until=lambda o: b.rig.sample.x < 0.19)
    b.inject(InjectKind.CLEAR)
    b.run(200)
    b.cmd("enable")
    b.run(100)
    assert b.drive.state is S.ENABLED
    b.inject(InjectKind.STEP, magnitude=-400.0)  # out again, while enabled: the check's rising edge
    out = b.run(2000, until=lambda o: o.state is not S.ENABLED)
    assert F.END_POSITION in [r.code for r in b.drive.faults] and out.state in (S.QUICK_STOP, S.DISABLED)


def test_run_with_a_trajectory_beyond_the_stroke_exits_2_with_the_rig_safe(tmp_path):
    import json
    import subprocess
    import tempfile

    from conftest import PNEUSERVO, REPO

    d = tempfile.mkdtemp(prefix="psst-", dir="/tmp")  # AF_UNIX paths are short
    res = subprocess.run(PNEUSERVO + ["run", "--socket", f"{d}/s.sock", "--duration", "5", "--no-realtime",
                                      "--trajectory", "sine:amplitude=0.2,frequency=1"],
                         cwd=REPO, capture_output=True, text=True, timeout=120)
    assert res.returncode == 2
    err = res.stderr.strip().splitlines()[-1]
    assert err.startswith("pneuservo run: start-up refused, the rig was put in its safe state: trajectory: ")
    assert "outside the software end positions" in err
    summary = json.loads(res.stdout.strip().splitlines()[-1])
    assert summary["reason"] == "refused" and summary["state"] == "disabled" and summary["t"] < 1.0
    assert summary["dsp"]["state"] == "SAFE" and summary["dsp"]["voltage"] == 0.0
    assert summary["rig"]["commands"] == 0  # never enabled: nothing reached the valve
