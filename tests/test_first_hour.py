"""What a new user meets in the first hour: each refusal is one exact line and no traceback,
`run` ends with a summary, JSON is standard, help is plain text, --version answers."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import PNEUSERVO, REPO
from pneuservo.cli.main import SUBCOMMANDS, main
from pneuservo.daemon.telemetry import recording_target

CALM = ["--set", "safety.overrun_max=1000"]  # a shared CI machine stalls for ms (see test_daemon_run)


def cli(*args: str, cwd: Path = REPO, timeout: float = 120, shell: bool = False) -> subprocess.CompletedProcess:
    cmd = args[0] if shell else PNEUSERVO + list(args)
    return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout, shell=shell,
                          executable="/bin/bash" if shell else None)


def strict(text: str):
    """json.loads that refuses NaN and Infinity, as any non-Python JSON parser does."""
    def bad(token: str):
        raise ValueError(f"not JSON: {token}")
    return json.loads(text, parse_constant=bad)


def refused(res: subprocess.CompletedProcess, line: str) -> None:
    assert res.returncode == 2, res.stderr
    assert res.stderr == line + "\n" and res.stdout == ""


def test_simulate_into_a_missing_directory(tmp_path):
    refused(cli("simulate", "--duration", "0.1", "--out", "nodir/run.csv", cwd=tmp_path),
            "pneuservo simulate: --out nodir/run.csv: no directory nodir")
    refused(cli("simulate", "--duration", "0.1", "--plot", "nodir/run.png", cwd=tmp_path),
            "pneuservo simulate: --plot nodir/run.png: no directory nodir")


def test_paper_into_a_directory_that_cannot_be_made(tmp_path):
    (tmp_path / "file").write_text("x")
    refused(cli("paper", "--out", "file/paper", cwd=tmp_path),
            "pneuservo paper: --out file/paper: cannot create it: Not a directory")


def test_check_config_into_a_closed_pipe_is_quiet():
    res = cli(f"set -o pipefail; {' '.join(PNEUSERVO)} check-config | head -2", shell=True)
    assert res.returncode == 0 and res.stderr == "", res.stderr
    assert len(res.stdout.splitlines()) == 2


def test_an_empty_config_file_is_refused(tmp_path):
    for text in ("", "# only a comment\n"):
        (tmp_path / "empty.yaml").write_text(text)
        refused(cli("check-config", "empty.yaml", cwd=tmp_path),
                "pneuservo check-config: empty.yaml: no settings (empty, or only comments): refused as a likely "
                "truncated write; {} means all defaults")
    (tmp_path / "empty.yaml").write_text("{}\n")
    assert cli("check-config", "empty.yaml", cwd=tmp_path).returncode == 0


EXPECTED = "expected a .npy file of telemetry records, as pneuservo run --record and ctl record write"


@pytest.mark.parametrize("name,content,what", [
    ("run.csv", b"t,x\n0,0.1\n", "a text file (first line 't,x')"),
    ("bad.npy", bytes(range(128, 256)) * 4, "a binary file of unknown format"),
    ("empty.npy", b"", "an empty file"),
    ("obj.npy", None, "a .npy file of Python objects or a damaged one"),
    ("floats.npy", np.zeros(3), "a .npy file with a float64 array of shape (3,)"),
])
def test_plot_says_what_a_foreign_file_is(tmp_path, name, content, what):
    path = tmp_path / name
    if content is None:
        np.save(path, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    elif isinstance(content, bytes):
        path.write_bytes(content)
    else:
        np.save(path, content)
    res = cli("plot", name, cwd=tmp_path)
    refused(res, f"pneuservo plot: {name}: {what}, not a pneuservo recording ({EXPECTED})")
    assert "pickle" not in res.stderr


def test_record_paths_follow_one_rule(tmp_path):
    rec = tmp_path / "recordings"
    assert recording_target(rec, "a.npy", "") == (rec / "a.npy", True)  # the directory itself: created
    rec.mkdir()
    assert recording_target(rec, str(rec / "b.npy"), "") == (rec / "b.npy", False)  # absolute, inside
    assert recording_target(rec, None, "run-1.npy") == (rec / "run-1.npy", False)
    for path, why in ((str(tmp_path / "c.npy"), "outside telemetry.directory"),
                      ("../d.npy", "outside telemetry.directory"),
                      ("sub/e.npy", f"no directory {rec / 'sub'} (only telemetry.directory itself is created)")):
        with pytest.raises(ValueError, match=re.escape(why)):
            recording_target(rec, path, "")


def test_run_record_refusals_come_before_the_rig(tmp_path):
    refused(cli("run", "--duration", "1", "--record", "nodir/run.npy", cwd=tmp_path),
            "pneuservo run: --record nodir/run.npy: no directory recordings/nodir "
            "(only telemetry.directory itself is created)")
    refused(cli("run", "--duration", "1", "--record", "/etc/run.npy", cwd=tmp_path),
            "pneuservo run: --record /etc/run.npy: outside telemetry.directory (recordings): "
            "a recording path is relative to it and stays inside it")
    assert not (tmp_path / "recordings").exists()  # a refused run creates nothing
    # a telemetry.directory that cannot be created: refused here, not claimed in the summary
    # after the service failed to create it
    (tmp_path / "afile").write_text("")
    refused(cli("run", "--duration", "1", "--set", "telemetry.directory=afile/rec", "--record", "run.npy",
                cwd=tmp_path),
            "pneuservo run: --record run.npy: cannot create telemetry.directory afile/rec: Not a directory")


def test_run_ends_with_a_summary_and_strict_json(tmp_path):
    res = cli("run", "--no-realtime", "--duration", "2", "--trajectory", "sine:amplitude=0.02,frequency=1",
              "--record", "run.npy", "--socket", str(tmp_path / "s.sock"), *CALM, cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    final = strict(res.stdout)
    tr = final["tracking"]
    assert 1.9 < tr["enabled_time"] <= 2.0 and 0 < tr["rms_error"] <= tr["max_error"] < 0.01
    assert tr["valve_switches"] >= 0 and final["recording"] == {"path": "recordings/run.npy",
                                                                  "created": "recordings"}
    block = res.stderr.splitlines()[-6:]
    assert block[0] == "pneuservo run: stopped after 2.0 s (duration), drive disabled"
    assert re.fullmatch(r"  tracking while enabled \(2\.0 s\): RMS error [0-9.]+ mm, max [0-9.]+ mm", block[1])
    assert re.fullmatch(r"  valve: \d+ switchings, [0-9.e+-]+ a second enabled", block[2])
    assert re.fullmatch(r"  loop: \d+ cycles, \d+ overruns, wake latency p99 \d+ us", block[3])
    assert block[4:] == ["  faults: none", "  recording: recordings/run.npy (created recordings)"]
    assert (tmp_path / "recordings" / "run.npy").exists()


def test_a_second_run_is_refused_before_it_opens_the_rig(tmp_path):
    sock = tmp_path / "s.sock"
    first = subprocess.Popen(PNEUSERVO + ["run", "--socket", str(sock), *CALM], cwd=tmp_path,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        while not sock.exists():
            assert first.poll() is None and time.monotonic() < deadline
            time.sleep(0.1)
        res = cli("run", "--socket", str(sock), "--duration", "1", cwd=tmp_path)
        # one line and nothing else: no start-up log, no rig configured, activated or made safe
        refused(res, f"pneuservo run: another daemon (pid {first.pid}) holds {sock}.lock: "
                     "stop it, or give this one its own --socket")
        assert first.poll() is None
    finally:
        first.send_signal(signal.SIGTERM)
        first.wait(30)
    assert first.returncode == 0


def test_sim_plant_summary_is_strict_json():
    res = cli("sim-plant", "--serial-pty", "--duration", "0.5")
    assert res.returncode == 0, res.stderr
    strict(res.stdout.splitlines()[-1])


def help_text(capsys, *args: str) -> str:
    with pytest.raises(SystemExit) as exc:
        main([*args, "--help"])
    assert exc.value.code == 0
    return capsys.readouterr().out


def test_version_and_plain_help(capsys):
    res = cli("--version")
    assert res.returncode == 0 and re.fullmatch(r"pneuservo \d+\.\d+\.\d+\n", res.stdout)
    for name in ["", *SUBCOMMANDS]:
        assert "`" not in help_text(capsys, *([name] if name else [])), f"markup in pneuservo {name} --help"
    for sub in ("status", "move", "trajectory", "gains", "record"):
        assert "`" not in help_text(capsys, "ctl", sub)


def test_ctl_record_help_states_the_rule(capsys):
    out = " ".join(help_text(capsys, "ctl", "record").split())
    assert "relative to telemetry.directory" in out and "inside it" in out



@pytest.mark.parametrize("args,expected", [
    (["ctl", "move", "nan"], "argument position: not a finite number: 'nan'"),
    (["ctl", "move", "0.1", "--vmax", "inf"], "argument --vmax: not a finite number: 'inf'"),
    (["simulate", "--duration", "x"], "argument --duration: not a number: 'x'"),
    (["run", "--duration=-inf"], "argument --duration: not a finite number"),
    (["simulate", "--controller", "psd"], "argument --controller: invalid choice: 'psd'"),
    (["ctl"], "the following arguments are required: COMMAND"),
    (["bogus"], "invalid choice: 'bogus'"),
])
def test_argument_refusals_are_one_line_and_name_the_argument(capsys, args, expected):
    # "nan" used to pass float() and reach the daemon as JSON null, refused as "got None".
    with pytest.raises(SystemExit) as exc:
        main(args)
    err = capsys.readouterr().err
    assert exc.value.code == 2
    assert err.count("\n") == 1 and expected in err and "usage:" not in err, err
