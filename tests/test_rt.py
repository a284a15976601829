"""Real-time measures: each is reported, none raises, refusals carry the reason.

Run in a child process so that SCHED_FIFO, mlockall and affinity never touch the test
runner itself."""

from __future__ import annotations

import json
import os
import socket
import struct
import subprocess
import sys

import pytest

from pneuservo.daemon import notify

CHILD = r"""
import json, os, sys
from pneuservo.daemon import rt
cfg = rt.RealtimeConfig(cpus=tuple(json.loads(sys.argv[1])), priority=int(sys.argv[2]))
ms = rt.apply(cfg) + [rt.set_gc("freeze")]
import gc
out = {"measures": [m.as_dict() for m in ms], "gc_enabled": gc.isenabled(),
       "frozen": gc.get_freeze_count(), "sched": os.sched_getscheduler(0),
       "affinity": sorted(os.sched_getaffinity(0)), "switch": sys.getswitchinterval()}
rt.restore_gc()
out["gc_after"] = gc.isenabled()
print(json.dumps(out))
"""


def run_child(cpus: list[int], priority: int = 10) -> dict:
    res = subprocess.run([sys.executable, "-c", CHILD, json.dumps(cpus), str(priority)], capture_output=True,
                         text=True, timeout=30)
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout)


def by_name(rep: dict) -> dict:
    return {m["name"]: m for m in rep["measures"]}


def test_each_measure_is_reported():
    cpu = min(os.sched_getaffinity(0))
    rep = run_child([cpu])
    m = by_name(rep)
    assert set(m) == {"affinity", "mlockall", "timer_slack", "switch_interval", "cpu_dma_latency", "sched_fifo",
                      "gc"}
    assert all(isinstance(v["detail"], str) and v["detail"] for v in m.values())
    assert m["switch_interval"]["applied"] and rep["switch"] == pytest.approx(2e-4)
    assert m["timer_slack"]["applied"] and m["timer_slack"]["detail"] == "1000 ns"
    assert m["affinity"]["applied"] and rep["affinity"] == [cpu]
    assert m["gc"]["applied"] and not rep["gc_enabled"] and rep["frozen"] > 1000 and rep["gc_after"]
    if os.geteuid() == 0:  # root here: the privileged ones work too
        assert m["sched_fifo"]["applied"] and rep["sched"] == os.SCHED_FIFO
        assert m["mlockall"]["applied"]
        assert m["cpu_dma_latency"]["applied"] == os.path.exists("/dev/cpu_dma_latency")


def test_refusals_are_reported_not_raised():
    rep = run_child([4096], priority=0)  # a CPU nobody has, and FIFO not asked for
    m = by_name(rep)
    assert not m["affinity"]["applied"] and "4096" in m["affinity"]["detail"]
    assert not m["sched_fifo"]["applied"] and "priority is 0" in m["sched_fifo"]["detail"]
    assert rep["sched"] == os.SCHED_OTHER


def test_sd_notify_reaches_a_real_datagram_socket(tmp_path, monkeypatch):
    path = tmp_path / "notify.sock"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as srv:
        srv.bind(str(path))
        srv.settimeout(2)
        monkeypatch.setenv("NOTIFY_SOCKET", str(path))
        try:
            assert notify.sd_notify("READY=1\nSTATUS=disabled")
            assert srv.recv(256) == b"READY=1\nSTATUS=disabled"
            assert notify.sd_notify("WATCHDOG=1")
            assert srv.recv(256) == b"WATCHDOG=1"
        finally:
            notify.close()


def test_sd_notify_abstract_socket_and_no_socket(monkeypatch):
    name = f"pneuservo-test-{os.getpid()}"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as srv:
        srv.bind(b"\0" + name.encode())
        srv.settimeout(2)
        monkeypatch.setenv("NOTIFY_SOCKET", "@" + name)
        try:
            assert notify.sd_notify("STOPPING=1")
            assert srv.recv(256) == b"STOPPING=1"
        finally:
            notify.close()
    monkeypatch.delenv("NOTIFY_SOCKET")
    assert notify.sd_notify("READY=1") is False  # no systemd: a no-op


def test_watchdog_interval(monkeypatch):
    monkeypatch.delenv("WATCHDOG_USEC", raising=False)
    assert notify.watchdog_interval() is None
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")
    assert notify.watchdog_interval() == 1.0
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid() + 1))
    assert notify.watchdog_interval() is None  # meant for another process


def test_dma_latency_request_is_written_and_a_missing_device_is_reported(tmp_path):
    from pneuservo.daemon import rt

    target = tmp_path / "cpu_dma_latency"
    target.write_bytes(b"")
    assert rt.hold_dma_latency(0, str(target)).applied
    assert target.read_bytes() == struct.pack("i", 0)  # the 32-bit request the kernel reads
    missing = rt.hold_dma_latency(0, str(tmp_path / "nope"))
    assert not missing.applied and "No such file" in missing.detail
    assert not rt.hold_dma_latency(-1).applied
