"""The real-time measures the loop process takes, each reported, none fatal.

Each ``set_*``/``lock_*`` function tries one measure and returns a ``Measure`` (applied or
not, and why); ``apply(cfg)`` takes all of them in a fixed order and returns the list, which
the loop sends as one start-up event. A measure the OS refuses (no CAP_SYS_NICE, no
RLIMIT_MEMLOCK, a CPU outside the cgroup's set) is reported as unavailable and the loop
runs without it: on a development PC the daemon must still work, only with more jitter.
Under systemd SCHED_FIFO and mlockall need LimitRTPRIO= and LimitMEMLOCK= in the unit.

The garbage collector. The cycle allocates only short-lived, acyclic objects (floats, the
odd tuple), which reference counting frees at once; the collector would only ever find
the cycles that exceptions and command dicts leave behind, and a full collection of the
start-up heap (numpy, scipy, cantools: some 10^5 objects) takes milliseconds. So, policy
'freeze' (the default): after start-up ``gc.freeze()`` moves every object alive into the
permanent generation, which no collection scans, and ``gc.disable()`` stops the automatic
collections that allocation counts would trigger at a random cycle. The loop then runs
``gc.collect(1)`` itself, once per ``gc_interval``, and only in a cycle whose work left at
least ``gc_budget`` before the next deadline: generations 0 and 1 hold only what the loop
made since, so the collection is short (tens of us) and lands in idle time. Generation 2
is never collected in the loop; what reaches it (nothing, in a healthy run) would leak
slowly rather than stall a cycle. 'disable' is the same without the freeze (each controlled
collection then also scans whatever start-up left in generations 0 and 1; gen 2 is never
collected either way). 'default' leaves Python's collector alone, for comparison.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import struct
import sys
from dataclasses import dataclass
from typing import Literal

from pneuservo.config.typed import Invalid, spec

MCL_CURRENT = 1
MCL_FUTURE = 2
PR_SET_TIMERSLACK = 29
PR_GET_TIMERSLACK = 30


@dataclass(frozen=True)
class RealtimeConfig:
    """Section 'realtime': what the loop process asks of the OS, and its wake-up policy."""

    enabled: bool = spec(True, doc="take the measures below (pneuservo run --no-realtime: false)")
    priority: int = spec(80, ge=0, le=99, doc="SCHED_FIFO priority; 0 = stay SCHED_OTHER")
    cpus: tuple[int, ...] = ()  # CPU affinity of the loop process; empty = leave it
    mlockall: bool = spec(True, doc="lock current and future pages (MCL_CURRENT | MCL_FUTURE)")
    timer_slack: float = spec(1e-6, ge=0, le=0.05, unit="s", doc="prctl PR_SET_TIMERSLACK; 0 = leave")
    switch_interval: float = spec(2e-4, gt=0, le=0.1, unit="s", doc="sys.setswitchinterval")
    spin: float = spec(2e-4, ge=0, le=0.01, unit="s", doc="busy-wait this long before each deadline")
    prefetch: float = spec(0.5, ge=0, le=1, doc="the share of the spin, from its start, in which the rig takes "
                           "the frames that arrive (Rig.prefetch; links with a file descriptor only); 0: off")
    cpu_dma_latency: int = spec(0, ge=-1, le=10_000_000, unit="us",
                                doc="hold /dev/cpu_dma_latency at this while running (-1: leave)")
    gc: Literal["freeze", "disable", "default"] = "freeze"
    gc_interval: float = spec(1.0, gt=0, unit="s", doc="controlled gc.collect(1) at most this often")
    gc_budget: float = spec(3e-4, ge=0, unit="s", doc="... and only with this much time left in the cycle")
    phase_cpu: bool = spec(False, doc="diagnostic: also record each phase's thread CPU time (7 "
                                      "clock_gettime(CLOCK_THREAD_CPUTIME_ID) a cycle), beside its wall time")

    def check(self) -> None:
        for i, cpu in enumerate(self.cpus):
            if cpu < 0:
                raise Invalid(f"cpus[{i}]", f"must be >= 0, got {cpu}")


@dataclass(frozen=True)
class Measure:
    name: str
    applied: bool
    detail: str  # what was set, or why not

    def as_dict(self) -> dict:
        return {"name": self.name, "applied": self.applied, "detail": self.detail}


def _libc() -> ctypes.CDLL:
    return ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)


def _oserror(exc: OSError) -> str:
    return exc.strerror or str(exc)


def set_fifo(priority: int) -> Measure:
    if priority <= 0:
        return Measure("sched_fifo", False, "realtime.priority is 0: SCHED_OTHER kept")
    if not hasattr(os, "sched_setscheduler"):
        return Measure("sched_fifo", False, "os.sched_setscheduler is not available on this OS")
    try:
        hi = os.sched_get_priority_max(os.SCHED_FIFO)
        prio = min(priority, hi)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
    except OSError as exc:
        return Measure("sched_fifo", False, f"{_oserror(exc)} (needs CAP_SYS_NICE or LimitRTPRIO={priority})")
    return Measure("sched_fifo", True, f"priority {prio}")


def lock_memory() -> Measure:
    try:
        libc = _libc()
    except OSError as exc:
        return Measure("mlockall", False, f"no libc: {exc}")
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
        err = ctypes.get_errno()
        return Measure("mlockall", False, f"{os.strerror(err)} (needs CAP_IPC_LOCK or LimitMEMLOCK=infinity)")
    return Measure("mlockall", True, "MCL_CURRENT|MCL_FUTURE")


def set_affinity(cpus: tuple[int, ...]) -> Measure:
    if not cpus:
        return Measure("affinity", False, "realtime.cpus is empty: affinity left as is")
    if not hasattr(os, "sched_setaffinity"):
        return Measure("affinity", False, "os.sched_setaffinity is not available on this OS")
    try:
        os.sched_setaffinity(0, set(cpus))
    except OSError as exc:
        allowed = sorted(os.sched_getaffinity(0))
        return Measure("affinity", False, f"CPUs {list(cpus)}: {_oserror(exc)} (allowed: {allowed})")
    return Measure("affinity", True, f"CPUs {sorted(os.sched_getaffinity(0))}")


def set_timer_slack(slack: float) -> Measure:
    if slack <= 0:
        return Measure("timer_slack", False, "realtime.timer_slack is 0: left as is")
    if not sys.platform.startswith("linux"):
        return Measure("timer_slack", False, "prctl(PR_SET_TIMERSLACK) is Linux only")
    ns = max(1, round(slack * 1e9))  # 0 would mean 'reset to the default' (50 us)
    try:
        libc = _libc()
    except OSError as exc:
        return Measure("timer_slack", False, f"no libc: {exc}")
    prctl = libc.prctl
    prctl.argtypes = [ctypes.c_int, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong]
    if prctl(PR_SET_TIMERSLACK, ns, 0, 0, 0) != 0:
        return Measure("timer_slack", False, os.strerror(ctypes.get_errno()))
    got = prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0)
    return Measure("timer_slack", True, f"{got} ns")


_dma_fd: int | None = None  # held open for the life of the process: closing it lifts the request


def hold_dma_latency(us: int, path: str = "/dev/cpu_dma_latency") -> Measure:
    """A PM QoS request that keeps the CPUs out of idle states slower to leave than ``us``.

    A sleeping loop wakes through the CPU's idle exit; on this kind of guest (the haltpoll
    cpuidle driver) and on many rig PCs that exit is the tail of the wake latency. cyclictest
    makes the same request by default, so without it the two are not compared alike. The
    kernel keeps the request while the file stays open and drops it when the process exits.
    """
    global _dma_fd
    if us < 0:
        return Measure("cpu_dma_latency", False, "realtime.cpu_dma_latency is -1: left as is")
    try:
        fd = os.open(path, os.O_WRONLY)
    except OSError as exc:
        return Measure("cpu_dma_latency", False, f"{path}: {_oserror(exc)} (needs root or a udev rule, see systemd/)")
    try:
        os.write(fd, struct.pack("i", us))
    except OSError as exc:
        os.close(fd)
        return Measure("cpu_dma_latency", False, f"{path}: {_oserror(exc)}")
    if _dma_fd is not None:
        os.close(_dma_fd)
    _dma_fd = fd
    return Measure("cpu_dma_latency", True, f"{us} us while the loop runs")


def set_switch_interval(interval: float) -> Measure:
    """Bounds how long another thread (a library's, multiprocessing's feeder) can hold the GIL
    while the loop waits for it."""
    try:
        sys.setswitchinterval(interval)
    except ValueError as exc:
        return Measure("switch_interval", False, str(exc))
    return Measure("switch_interval", True, f"{sys.getswitchinterval() * 1e6:.0f} us")


def set_gc(policy: str) -> Measure:
    """Call after start-up (everything imported and built), just before the first cycle."""
    if policy == "default":
        gc.enable()
        return Measure("gc", False, "realtime.gc is 'default': automatic collections kept")
    gc.collect()
    frozen = 0
    if policy == "freeze":
        gc.freeze()
        frozen = gc.get_freeze_count()
    gc.disable()
    return Measure("gc", True, f"{policy}: automatic collections off, {frozen} objects frozen")


def restore_gc() -> None:
    """Undo set_gc at the end of a run (the stop path allocates freely)."""
    gc.unfreeze()
    gc.enable()


def apply(cfg: RealtimeConfig) -> list[Measure]:
    """Take every measure of ``cfg`` (none if ``cfg.enabled`` is false) except gc, which the
    loop applies last with ``set_gc``; never raises."""
    if not cfg.enabled:
        return [Measure("realtime", False, "disabled (--no-realtime or realtime.enabled: false)")]
    measures = []
    for fn, arg in ((set_affinity, cfg.cpus), (lock_memory, None), (set_timer_slack, cfg.timer_slack),
                    (set_switch_interval, cfg.switch_interval), (hold_dma_latency, cfg.cpu_dma_latency),
                    (set_fifo, cfg.priority)):
        try:
            measures.append(fn() if arg is None else fn(arg))
        except Exception as exc:  # noqa: BLE001 - a measure must never stop the daemon
            measures.append(Measure(fn.__name__, False, f"{type(exc).__name__}: {exc}"))
    return measures
