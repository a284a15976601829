"""Shared fixtures: a private network namespace for the cross-process bench."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Iterator

import pytest
from hypothesis import settings

from hal.bench.netns import NetNs

# Property tests check behaviour, not speed: on a shared 2-core machine an example can take
# longer than hypothesis's 200 ms default deadline without anything being wrong.
settings.register_profile("pneuservo", deadline=None)
settings.load_profile("pneuservo")

REPO = Path(__file__).resolve().parent.parent
PNEUSERVO = [sys.executable, "-m", "pneuservo.cli.main"]  # what the `pneuservo` script runs
PROBE = [sys.executable, "-m", "hal.bench.probe"]
# The 1 kHz bench processes run under SCHED_FIFO where allowed, as on a rig PC: this machine
# is shared, and under a normal policy the other load decides the sensor rate.
RT = ["--realtime", "10"] if os.geteuid() == 0 else []
# The bench clients account for every frame; a shared VM can stall a vCPU for tens of ms
# (seen: 22 ms on a quiet CI machine), which must not end the run as a sensor time-out.
STALL_TOLERANT = ["--set", "rig.sensor_timeout=0.25"]


@pytest.fixture(autouse=True)
def private_runtime_dir(tmp_path_factory, monkeypatch) -> None:
    """A daemon a test starts without --socket binds in $XDG_RUNTIME_DIR (pneuservo.daemon.paths):
    each test gets its own, so concurrent test runs on one machine never meet on /tmp's socket.
    Its fault history (pneuservo.daemon.faultlog) goes to $XDG_STATE_HOME, the test's own too:
    the suite's provoked faults never reach the user's ~/.local/state/pneuservo."""
    d = tmp_path_factory.mktemp("xdg")
    d.chmod(0o700)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(d))
    monkeypatch.setenv("XDG_STATE_HOME", str(d / "state"))
    monkeypatch.delenv("STATE_DIRECTORY", raising=False)


@pytest.fixture
def netns() -> Iterator[NetNs]:
    """A fresh network namespace (lo only, multicast routed on it) per test; torn down after,
    with every process started in it. Each test has its own, so concurrent tests cannot hear
    each other even on the same multicast group."""
    ns = NetNs()
    try:
        yield ns
    finally:
        ns.close()
    assert ns.closed_cleanly, "a process started in the namespace had to be killed"


def last_json(text: str) -> dict:
    """The last line of a process's stdout that is a JSON object (its summary)."""
    for line in reversed(text.strip().splitlines()):
        if line.startswith("{"):
            return json.loads(line)
    raise AssertionError(f"no JSON summary in output: {text!r}")


def finish(proc: subprocess.Popen, timeout: float = 20.0) -> tuple[int, str, str]:
    """Wait for a process started with pipes; return (returncode, stdout, stderr)."""
    out, err = proc.communicate(timeout=timeout)
    return proc.returncode, out, err
