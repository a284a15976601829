"""Motion inside the stroke: trajectories checked whole before they start, braking to a
margin inside the end positions, an enable outside them a recovery (only a move inside). In-process rig, simulated time."""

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
    ("ramp:slope=1", "a stop from 1 m/s needs 256 mm"),  # 2 m/s^2 and 200 m/s^3: it could not brake in time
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


def _pulled_out(bench):
    """A drive disabled with the piston pulled out past safety.x_max = 0.2 m, against its hard
    stop at 0.3 m, as a coast after a fault leaves it (valve safe)."""
    b = bench(safety__x_max=0.2)
    b.run(50)
    b.inject(InjectKind.STEP, magnitude=-150.0)  # pulls the rod out while disabled: valve safe
    b.run(800)
    b.inject(InjectKind.CLEAR)
    b.run(300)
    assert b.rig.sample.x > 0.2 + b.cfg.safety.x_margin and b.drive.faults == []  # disabled: no fault
    return b


def test_enable_outside_the_end_positions_recovers_with_a_move_inside_and_then_the_check_fires(bench):
    b = _pulled_out(bench)
    x = b.rig.sample.x
    assert b.cmd("enable")["recovering"] is True and b.drive.state is S.ENABLED
    b.run(300)
    assert b.drive.faults == [] and abs(b.rig.sample.x - x) < 1e-3  # held where it is
    for name, args, why in (("trajectory", {"spec": "sine:amplitude=0.01,frequency=1"}, "move it inside first"),
                            ("move", {"position": 0.25}, "outside the software end positions")):
        with pytest.raises(CommandError) as exc:
            b.cmd(name, **args)
        assert str(exc.value).startswith(name + ": ") and why in str(exc.value) and "\n" not in str(exc.value)
    assert b.drive.gen.mode.value == "hold"  # nothing changed
    b.cmd("move", position=0.15)
    b.run(3000, until=lambda o: o.motion_done)
    assert abs(b.rig.sample.x - 0.15) < 1e-3 and b.drive.faults == []
    assert b.drive.status()["recovering"] is False  # inside: the normal band from now on
    b.cmd("trajectory", spec="sine:amplitude=0.01,frequency=1")
    b.run(1000)
    b.cmd("move", position=0.15)
    b.run(1000, until=lambda o: o.motion_done)
    b.inject(InjectKind.STEP, magnitude=-400.0)  # out again, while enabled: the check's rising edge
    out = b.run(2000, until=lambda o: o.state is not S.ENABLED)
    assert F.END_POSITION in [r.code for r in b.drive.faults] and out.state in (S.QUICK_STOP, S.DISABLED)


def test_a_ramp_that_could_not_brake_before_the_end_position_is_refused(bench):
    b = bench().enabled()
    b.cmd("move", position=0.035)
    b.run(2000, until=lambda o: o.motion_done)
    with pytest.raises(CommandError) as exc:  # 0.5 m/s needs 65.5 mm to stop, 25 mm are left
        b.cmd("trajectory", spec="ramp:slope=-0.5")
    assert "a stop from 0.5 m/s needs 65.5 mm" in str(exc.value) and "and 25 mm are left" in str(exc.value)
    b.cmd("trajectory", spec="ramp:slope=-0.05")  # 1.1 mm: braked in time
    b.run(2000)
    assert b.drive.state is S.ENABLED and b.rig.sample.x > b.cfg.safety.x_min
    assert [r.code for r in b.drive.faults] == [F.REFERENCE_CLIPPED]


def test_no_trajectory_starts_outside_the_end_positions_even_one_that_ends_inside(bench):
    b = bench(safety__x_min=0.17)  # the piston starts at 0.15 m
    b.run(300)
    for spec in ("step:height=0.03", "const:value=0.05", "sine:amplitude=0.005,frequency=1,offset=0.04"):
        why = b.drive.trajectory_refusal("trajectory", {}, parse(spec), b.drive.x)  # the start-up check's
        assert why.startswith("trajectory: refused: the piston at 0.15") and why.endswith("move it inside first")


def test_a_recovery_that_is_pushed_further_out_stops_on_the_end_position_check(bench):
    b = bench(safety__x_max=0.12)  # the piston starts at 0.15 m: outside
    b.run(300)
    x = b.rig.sample.x
    assert b.cmd("enable")["recovering"] is True
    b.inject(InjectKind.STEP, magnitude=-400.0)  # further out than where it was enabled
    out = b.run(2000, until=lambda o: o.state is not S.ENABLED)
    rec = next(r for r in b.drive.faults if r.code is F.END_POSITION)
    assert rec.value > x + b.cfg.safety.x_margin - 1e-4 and out.state in (S.QUICK_STOP, S.DISABLED)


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


def test_a_quick_stop_holds_until_the_piston_has_stopped_then_disables(bench):
    """An end-position stop that finds a heavy piston still moving (a 2 m/s move on 1.5 kg
    overshoots 0.29 m) holds it with the law until it is still, rather than letting it coast
    with the outputs safe (it had disabled 2 ms after the fault at 0.5 m/s, and the piston fell back 45 mm)."""
    b = bench(simulator__nonlinear__cylinder__mass=1.5).enabled()
    b.cmd("move", position=0.29, vmax=2.0, amax=200.0, jmax=1e6)
    b.run(3000, until=lambda o: o.state is not S.ENABLED)
    assert [r.code for r in b.drive.faults] == [F.END_POSITION] and b.drive.state is S.QUICK_STOP
    t_fault = b.t
    b.run(2000, until=lambda o: o.state is S.DISABLED)
    d = b.cfg.drive
    assert b.drive.state is S.DISABLED and b.t - t_fault <= d.stop_timeout + 0.1
    assert abs(b.drive.x2) <= d.stop_speed  # still when the outputs went safe
    x = b.rig.sample.x
    b.run(1000)
    assert abs(b.rig.sample.x - x) < 0.002 and b.cfg.safety.x_min < x < 0.3  # and it stays there
