"""The machine side of the latency benchmark: cyclictest, the CPU idle request, other
real-time processes, and a description of the machine (benchmarks/loop_latency.py uses
these; benchmarks/run_all.py reports ``machine()``)."""

from __future__ import annotations

import contextlib
import math
import os
import platform
import re
import shutil
import struct
import subprocess
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from pneuservo.daemon.stats import (
    QUANTILES,  # the loop's own percentiles, for cyclictest too
)

PRIORITY = 50  # SCHED_FIFO of cyclictest and of the loop
LOOP_CPU = 0
HIST_US = 2000  # cyclictest -h: the same 2 ms span as LoopStats' histograms


# -- cyclictest ---------------------------------------------------------------------------

def parse_cyclictest(text: str) -> dict[str, Any]:
    """cyclictest -h -q output -> {'counts': [n per us bin], 'overflow', 'n', 'min_us',
    'avg_us', 'max_us'} (one thread)."""
    counts = [0] * HIST_US
    head: dict[str, int] = {}
    for line in text.splitlines():
        if line.startswith("#"):
            m = re.match(r"# (Total|Min Latencies|Avg Latencies|Max Latencies|Histogram Overflows):\s+(\d+)", line)
            if m:
                head[m.group(1)] = int(m.group(2))
            continue
        parts = line.split()
        if len(parts) >= 2 and parts[0].isdigit():
            k = int(parts[0])
            if k < HIST_US:
                counts[k] = int(parts[1])
    if "Max Latencies" not in head:
        raise RuntimeError(f"cyclictest printed no histogram summary: {text[-500:]!r}")
    overflow = head.get("Histogram Overflows", 0)
    return {"counts": counts, "overflow": overflow, "n": sum(counts) + overflow, "min_us": head["Min Latencies"],
            "avg_us": head.get("Avg Latencies", 0), "max_us": head["Max Latencies"]}


def hist_figures(h: dict[str, Any]) -> dict[str, float]:
    """p50/p99/p99.9/max [us] of a parsed cyclictest histogram, by LoopStats' convention:
    the upper edge of the bin (integer-us value k stands for [k, k+1) us), capped at the
    maximum; a rank in the overflow is the maximum."""
    n, counts, mx = h["n"], h["counts"], float(h["max_us"])
    out: dict[str, float] = {}
    for name, q in QUANTILES:
        rank = max(1, math.ceil(q * n))
        cum, val = 0, mx
        for k, c in enumerate(counts):
            cum += c
            if cum >= rank:
                val = min(k + 1.0, mx)
                break
        out[name] = val
    out["max"] = mx
    return out


def beyond(h: dict[str, Any], us: float) -> int:
    """Wake-ups of a cyclictest histogram later than ``us`` (bin k holds [k, k+1) us; the
    overflow is beyond 2 ms)."""
    hist = h["hist"]
    return sum(c for k, c in hist.items() if int(k) >= us) + h["overflow"]


def cyclictest(cycles: int) -> dict[str, Any]:
    exe = shutil.which("cyclictest")
    if exe is None:
        raise RuntimeError("cyclictest not found: apt-get install -y rt-tests")
    argv = [exe, "-m", "-p", str(PRIORITY), "-i", "1000", "-h", str(HIST_US), "-q", "-l", str(cycles),
            "-a", str(LOOP_CPU), "-t", "1"]
    res = subprocess.run(argv, capture_output=True, text=True, timeout=cycles / 1000 + 60, check=False)
    if res.returncode != 0:
        raise RuntimeError(f"cyclictest failed ({res.returncode}): {res.stderr.strip()[-500:]}")
    h = parse_cyclictest(res.stdout)
    hist = {str(k): c for k, c in enumerate(h["counts"]) if c}  # the non-empty 1 us bins
    out = {"cycles": h["n"], **hist_figures(h), "hist": hist, "overflow": h["overflow"],
           "command": " ".join(["cyclictest"] + argv[1:])}
    out["late_per_1e4"] = 1e4 * beyond(out, 1000) / max(h["n"], 1)  # woke more than a period late
    return out


def foreign_rt() -> set[str]:
    """User processes under SCHED_FIFO/RR that are not this benchmark's (not its descendants):
    'priority command' each. Kernel threads (no cmdline) are left out."""
    me, procs = os.getpid(), {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            stat = Path(f"/proc/{d}/stat").read_text()
            cmd = Path(f"/proc/{d}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
        except OSError:
            continue
        f = stat[stat.rindex(")") + 2:].split()  # fields from 'state' on: ppid is f[1], rt_priority f[37], policy f[38]
        procs[int(d)] = (int(f[1]), int(f[37]), int(f[38]), cmd)
    out = set()
    for pid, (ppid, prio, policy, cmd) in procs.items():
        if policy not in (1, 2) or not cmd:
            continue
        p, ours = ppid, pid == me
        while p > 1 and not ours:
            ours = p == me
            p = procs.get(p, (0,))[0]
        if not ours:
            out.add(f"{prio} {cmd[:120]}")
    return out


class RtWatch:
    """Samples foreign_rt() once a second in a thread, for the report's context."""

    def __init__(self) -> None:
        self.seen: dict[str, int] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(1.0):
            for k in foreign_rt():
                self.seen[k] = self.seen.get(k, 0) + 1

    def stop(self) -> dict[str, int]:
        self._stop.set()
        self._thread.join(5)
        return self.seen


@contextlib.contextmanager
def dma_latency_zero() -> Iterator[bool]:
    """Hold /dev/cpu_dma_latency at 0 us, as cyclictest does while it runs: the CPUs stay out
    of idle states that take time to leave (on a KVM guest with haltpoll: no HLT, so the host
    never deschedules the idle vCPU). Yields whether the request was taken."""
    try:
        fd = os.open("/dev/cpu_dma_latency", os.O_WRONLY)
    except OSError:
        yield False
        return
    try:
        os.write(fd, struct.pack("i", 0))
        yield True
    finally:
        os.close(fd)  # closing withdraws the request


def commit() -> str:
    """The repository's HEAD, '+dirty' if tracked files other than the benchmark results changed."""
    repo = Path(__file__).resolve().parent.parent
    try:
        head = subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no", "--",
                                ".", ":!benchmarks/*.json", ":!benchmarks/REPORT.md"],  # the results are not the code
                               capture_output=True, text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return head + ("+dirty" if dirty else "")


def provenance(script: str, argv: list[str] | None) -> dict[str, Any]:
    """What every benchmark JSON records about itself, taken at its start: the date (UTC),
    the commit, the command line as run, the machine with its load average; ``finish()``
    adds the load average at the end and the wall time."""
    import sys
    import time
    from datetime import UTC, datetime

    args = sys.argv[1:] if argv is None else argv
    return {"date": datetime.now(UTC).isoformat(timespec="seconds"), "commit": commit(),
            "command": " ".join(["python", script, *args]), "machine": machine(), "_t0": time.monotonic()}


def finish(meta: dict[str, Any]) -> dict[str, Any]:
    import time

    meta = dict(meta)
    meta["wall_s"] = round(time.monotonic() - meta.pop("_t0"), 1)
    meta["machine"] = {**meta["machine"], "load_average_end": [round(x, 2) for x in os.getloadavg()]}
    return meta


def machine() -> dict[str, Any]:
    """CPU model, cores, virtualisation, kernel, Python, load average (run_all reports it too)."""
    model = platform.processor()
    try:
        model = next(ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                     if ln.startswith("model name"))
    except (OSError, StopIteration):
        pass
    virt = ""
    try:
        virt = subprocess.run(["systemd-detect-virt"], capture_output=True, text=True, timeout=5,
                              check=False).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        pass
    try:  # a container reports itself; the hypervisor under it shows in lscpu
        hv = next((ln.split(":", 1)[1].strip() for ln in subprocess.run(
            ["lscpu"], capture_output=True, text=True, timeout=5, check=False).stdout.splitlines()
            if ln.startswith("Hypervisor vendor")), "")
    except (OSError, subprocess.SubprocessError):
        hv = ""
    virt = ", ".join(v for v in (virt, f"{hv} guest" if hv else "") if v and v != "none")
    return {"cpu": model, "cores": os.cpu_count(), "kernel": platform.release(), "python": platform.python_version(),
            "virtualisation": virt or "none detected", "load_average_start": [round(x, 2) for x in os.getloadavg()]}
