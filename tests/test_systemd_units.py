"""The systemd units: the keys the daemon relies on, and `systemd-analyze verify` (a test dependency:
Debian's systemd package, which .ci/run installs; without it the verify test fails)."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

SYSTEMD = Path(__file__).resolve().parent.parent / "systemd"
UNITS = ("pneuservo.service", "pneuservo-sim-plant.service")
INSTALLED = "/opt/pneuservo/bin/pneuservo"  # where systemd/README.md installs the venv


def parse(path: Path) -> dict[str, dict[str, list[str]]]:
    """A unit file as section -> key -> values (systemd keys repeat, so configparser would lose some)."""
    out: dict[str, dict[str, list[str]]] = {}
    section = None
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("["):
            section = out.setdefault(line.strip("[]"), {})
            continue
        key, sep, value = line.partition("=")
        assert sep and section is not None, f"{path.name}: not a key=value line: {raw!r}"
        section.setdefault(key.strip(), []).append(value.strip())
    return out


def one(unit: dict, section: str, key: str) -> str:
    values = unit[section].get(key)
    assert values, f"[{section}] {key} is missing"
    return values[-1]


@pytest.fixture(scope="module")
def daemon() -> dict:
    return parse(SYSTEMD / "pneuservo.service")


@pytest.fixture(scope="module")
def plant() -> dict:
    return parse(SYSTEMD / "pneuservo-sim-plant.service")


def test_daemon_is_notify_with_watchdog_reload_and_restart(daemon):
    s = "Service"
    assert one(daemon, s, "Type") == "notify"
    assert one(daemon, s, "NotifyAccess") == "main"
    assert re.fullmatch(r"\d+s", one(daemon, s, "WatchdogSec")) and 1 <= int(one(daemon, s, "WatchdogSec")[:-1]) <= 10
    assert one(daemon, s, "Restart") == "on-failure"
    assert one(daemon, s, "ExecReload") == "/bin/kill -HUP $MAINPID"
    assert one(daemon, s, "ExecStart").split()[:2] == [INSTALLED, "run"]
    # SIGTERM to the loop alone, so it can stop its service process after the telemetry is flushed
    assert one(daemon, s, "KillMode") == "mixed" and one(daemon, s, "KillSignal") == "SIGTERM"
    assert one(daemon, "Install", "WantedBy") == "multi-user.target"


def test_daemon_real_time_limits(daemon):
    s = "Service"
    assert one(daemon, s, "CPUSchedulingPolicy") == "fifo"
    prio, limit = int(one(daemon, s, "CPUSchedulingPriority")), int(one(daemon, s, "LimitRTPRIO"))
    assert 1 <= prio <= limit <= 99
    assert one(daemon, s, "LimitMEMLOCK") == "infinity"
    assert one(daemon, s, "CPUSchedulingResetOnFork") == "yes"  # the service process is not FIFO
    assert one(daemon, s, "RestrictRealtime") == "no"
    plant_prio = int(one(parse(SYSTEMD / "pneuservo-sim-plant.service"), s, "CPUSchedulingPriority"))
    assert plant_prio < prio


def test_daemon_user_socket_directory_and_hardening_keep_can_and_serial(daemon):
    s = "Service"
    assert one(daemon, s, "User") == one(daemon, s, "Group") == "pneuservo"
    assert "DynamicUser" not in daemon[s]
    assert "dialout" in one(daemon, s, "SupplementaryGroups").split()
    assert one(daemon, s, "RuntimeDirectory") == "pneuservo"  # /run/pneuservo: the socket's directory
    assert one(daemon, s, "RuntimeDirectoryMode") == "0750"
    for key, value in {"ProtectSystem": "strict", "ProtectHome": "yes", "NoNewPrivileges": "yes",
                       "PrivateTmp": "yes", "PrivateNetwork": "no", "PrivateDevices": "no",
                       "DevicePolicy": "closed"}.items():
        assert one(daemon, s, key) == value, key
    families = set(one(daemon, s, "RestrictAddressFamilies").split())
    assert {"AF_UNIX", "AF_CAN", "AF_NETLINK", "AF_INET"} <= families
    devices = {v.split()[0]: v.split()[1] for v in daemon[s]["DeviceAllow"]}
    assert devices["char-ttyUSB"] == devices["char-ttyACM"] == "rw"
    sysusers = (SYSTEMD / "pneuservo.sysusers").read_text()
    assert re.search(r"^u pneuservo ", sysusers, re.M) and re.search(r"^m pneuservo dialout$", sysusers, re.M)


def test_sim_plant_unit_runs_the_emulated_dsp_on_vcan(plant):
    s = "Service"
    argv = one(plant, s, "ExecStart").split()
    assert argv[:2] == [INSTALLED, "sim-plant"] and argv[argv.index("-c") + 1] == "vcan0"
    assert "vcan-bench.service" in one(plant, "Unit", "Requires").split()
    assert "vcan-bench.service" in one(plant, "Unit", "After").split()
    assert one(plant, s, "Restart") == "on-failure"
    assert {"AF_CAN", "AF_NETLINK"} <= set(one(plant, s, "RestrictAddressFamilies").split())
    assert (SYSTEMD / "vcan-bench.service").exists()


def test_systemd_analyze_verify_is_clean(tmp_path):
    """Both units, with vcan-bench.service beside them (sim-plant requires it). Paths that do
    not exist on this machine (the venv, /sbin/modprobe in a container) are pointed at real
    executables in the copies, since verify checks that every Exec command is executable."""
    analyze = shutil.which("systemd-analyze")
    assert analyze is not None, "systemd-analyze is not installed (Debian's systemd package; .ci/run installs it)"
    pneuservo = shutil.which("pneuservo") or str(Path(sys.executable).with_name("pneuservo"))
    assert os.access(pneuservo, os.X_OK), "the pneuservo entry point is not installed"
    for name in UNITS + ("vcan-bench.service",):
        text = (SYSTEMD / name).read_text().replace(INSTALLED, pneuservo)
        for cmd in set(re.findall(r"^Exec\w+=[-@:+!]*(/\S+)", text, re.M)):
            if not os.access(cmd, os.X_OK):
                text = text.replace(cmd, shutil.which(Path(cmd).name) or "/bin/true")
        (tmp_path / name).write_text(text)
    proc = subprocess.run([analyze, "verify", "--man=no", *(str(tmp_path / n) for n in UNITS)],
                          capture_output=True, text=True, timeout=60, cwd=tmp_path)
    ours = [line for line in (proc.stdout + proc.stderr).splitlines()
            if any(n in line for n in UNITS)]
    assert proc.returncode == 0 and not ours, proc.stdout + proc.stderr
