"""`pneuservo ctl` against the real daemon: output, exit codes and one-line refusals."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from pneuservo.cli import ctl
from pneuservo.cli.main import main
from test_service import Daemon


@pytest.fixture(scope="module")
def daemon():
    d = Daemon()
    yield d
    d.stop()
    assert d.proc.returncode == 0, d.logs[-2000:]


def run(capsys, daemon, *argv: str) -> tuple[int, str, str]:
    code = main(["ctl", "--socket", str(daemon.sock), *argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_status_is_readable_and_json_on_request(capsys, daemon):
    code, out, _ = run(capsys, daemon, "status")
    assert code == 0
    assert "state: disabled" in out.splitlines()
    assert "controller: mdsc" in out.splitlines()
    code, out, _ = run(capsys, daemon, "--json", "status")
    reply = json.loads(out)
    assert code == 0 and reply["ok"] and reply["result"]["state"] == "disabled"


def test_the_socket_comes_from_the_config_file(capsys, daemon):
    assert main(["ctl", "--config", str(daemon.config), "faults"]) == 0
    assert "faults:" in capsys.readouterr().out


def test_enable_and_move_with_wait(capsys, daemon):
    assert run(capsys, daemon, "enable")[0] == 0
    code, out, err = run(capsys, daemon, "move", "0.1", "--vmax", "0.3", "--tolerance", "0.002", "--wait")
    assert code == 0, err
    assert out.splitlines()[-1] == "motion complete"
    # what it prints is the status that showed the move done, not the reply from its start
    assert "motion_done: True" in out.splitlines() and "mode: move" in out.splitlines(), out
    x = next(float(line.split()[1]) for line in out.splitlines() if line.startswith("x: "))
    assert abs(x - 0.1) < 0.002, out
    assert abs(daemon.status()["x"] - 0.1) < 0.002
    assert run(capsys, daemon, "disable")[0] == 0


def test_refusals_exit_1_with_the_daemons_one_line_reason(capsys, daemon):
    code, out, err = run(capsys, daemon, "move", "0.5")
    assert (code, out) == (1, "")
    assert err == "pneuservo ctl: move: drive is disabled, not enabled\n"
    code, _, err = run(capsys, daemon, "gains", "mdsc", "k1=-1")
    assert (code, err) == (1, "pneuservo ctl: gains: mdsc.k1: must be > 0 1/s, got -1.0\n")
    code, _, err = run(capsys, daemon, "trajectory", "sin:amplitude=0.01")
    assert code == 1 and "unknown kind 'sin' (did you mean 'sine'?)" in err
    code, _, err = run(capsys, daemon, "controller", "psd")
    assert code == 1 and err.startswith("pneuservo ctl: controller: kind: must be one of pid, dsc, mdsc, ffopid")


def test_gains_take_yaml_values_and_apply(capsys, daemon):
    code, out, err = run(capsys, daemon, "gains", "mdsc", "k1=80", "beta_range=[0.5, 2]")
    assert code == 0, err
    assert "kind: mdsc" in out
    code, _, err = run(capsys, daemon, "gains", "mdsc", "k1")
    assert (code, err) == (2, "pneuservo ctl: gains: expected NAME=VALUE, got 'k1'\n")
    code, _, err = run(capsys, daemon, "gains", "mdsc", "k1=1", "k1=2")
    assert (code, err) == (2, "pneuservo ctl: gains: k1 given twice\n")


def test_controller_switch_is_answered_with_the_new_status(capsys, daemon):
    code, out, _ = run(capsys, daemon, "controller", "pid")
    assert code == 0 and "controller: pid" in out.splitlines()
    code, out, _ = run(capsys, daemon, "controller", "mdsc")
    assert code == 0 and "controller: mdsc" in out.splitlines()


def test_record_start_and_stop(capsys, daemon):
    code, out, err = run(capsys, daemon, "record", "start", "ctl.npy")
    assert code == 0, err
    code, out, _ = run(capsys, daemon, "record", "stop")
    assert code == 0
    fields = dict(line.split(": ", 1) for line in out.splitlines() if ": " in line)
    assert int(fields["records"]) == len(np.load(daemon.records / "ctl.npy")) > 0


def test_no_daemon_is_a_clear_error(capsys, tmp_path):
    code = main(["ctl", "--socket", str(tmp_path / "none.sock"), "status"])
    err = capsys.readouterr().err
    assert code == 2
    assert err == f"pneuservo ctl: no daemon answers: tried {tmp_path / 'none.sock'} (no such file)\n"


def test_without_socket_every_candidate_is_tried_in_order_and_named(capsys, tmp_path, monkeypatch):
    from pneuservo.daemon import paths

    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    monkeypatch.setattr(paths, "RUNTIME_DIR", tmp_path / "run")
    monkeypatch.setattr(paths, "TMP_DIR", tmp_path / "tmp")
    (tmp_path / "pneuservo.sock").touch()  # a stale file, not a socket anyone listens on
    code = main(["ctl", "status"])
    err = capsys.readouterr().err
    assert code == 2
    assert err == (f"pneuservo ctl: no daemon answers: tried {tmp_path}/pneuservo.sock (nothing listens), "
                   f"{tmp_path}/run/pneuservo.sock (no such file), {tmp_path}/tmp/pneuservo-{os.getuid()}.sock (no such file)\n")


def test_render_is_readable_with_units():
    st = {"state": "fault", "x": 0.123456789, "target": None, "u": 25000.0, "active_faults": ["end_position"],
          "loop": {"overruns": 0, "wake_p99": 2.5e-05},
          "faults": [{"code": 301, "level": "stop", "message": "x > x_max"}], "none": []}
    assert ctl.render(st) == [
        "state: fault", "x: 0.123457 m", "target: -", "u: 25000 Pa gauge", "active_faults: end_position", "loop:",
        "  overruns: 0", "  wake_p99: 2.5e-05 s", "faults:", "  - code=301, level=stop, message=x > x_max", "none: -"]
    assert ctl.render(st, human=True)[1:4] == ["x: 123.457 mm", "target: -", "u: 0.25 bar gauge"]
    assert ctl.render(st, human=True)[7] == "  wake_p99: 0.025 ms"
