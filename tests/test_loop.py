"""Loop.run in-process on the simulated rig, as run_loop builds it but without the service
process (its end of the real pipes, ring, status slot and shared LoopStats stays open here):
the per-cycle path's own figures and allocations."""

from __future__ import annotations

import gc
import sys

import pytest

from pneuservo.config.loader import load
from pneuservo.daemon import ipc
from pneuservo.daemon.commands import make_command
from pneuservo.daemon.drive import Drive, DriveState
from pneuservo.daemon.loop import Flags, Loop, open_rig
from pneuservo.daemon.timer import Simulated, Timer

SINE = "sine:amplitude=0.05,frequency=1"


class Harness:
    """A Loop on the in-process sim, paced by simulated time, enabled and tracking SINE."""

    def __init__(self, duration: float, *sets: str) -> None:
        cfg = load(None, sets)
        self.rig = open_rig(cfg)
        drive = Drive(cfg, cfg.loop.period, rig=self.rig)
        self.loop_end, self.service_end = ipc.make_channels(cfg)
        self.loop = Loop(cfg, self.rig, drive, self.loop_end, Timer(cfg.loop.period, Simulated()), Flags(), duration)
        self.loop.pending = [make_command("enable"), make_command("trajectory", {"spec": SINE})]

    def run(self) -> int:
        return self.loop.run()

    def close(self) -> None:
        self.rig.close()
        self.loop_end.close()
        self.service_end.close()


@pytest.fixture
def harness():
    made = []

    def make(duration: float, *sets: str) -> Loop:
        h = Harness(duration, *sets)
        made.append(h)
        return h.loop

    yield make
    for h in made:
        h.close()


def test_phase_cpu_records_each_phase_in_thread_cpu_time(harness):
    loop = harness(0.5, "realtime.phase_cpu=true")
    assert loop.run() == 0 and loop.drive.state is DriveState.ENABLED
    wall, cpu = loop.stats.summary(), loop.cpu_stats.summary()
    assert cpu["cycles"] == wall["cycles"] == 500
    for name, h in cpu["phases"].items():
        assert h["n"] == 500, name
        # the thread's CPU time within a phase cannot exceed its wall time (clock reads aside)
        assert h["mean"] <= wall["phases"][name]["mean"] * 1.05 + 2e-6, name
    assert cpu["phases"]["control"]["mean"] > 0  # the law ran: CPU time was spent


def test_without_phase_cpu_there_is_no_cpu_record(harness):
    loop = harness(0.05)
    loop.run()
    assert loop.cpu_stats is None


def test_the_whole_cycle_counts_the_statistics_record(harness):
    loop = harness(0.3)
    loop.run()
    s = loop.stats.summary()
    phases = sum(h["mean"] for h in s["phases"].values())
    assert s["cycle"]["mean"] > phases + 0.5e-6  # LoopStats.record's own time (a few us) is in the total


@pytest.mark.parametrize("kind", ["pid", "dsc", "mdsc", "ffopid"])
def test_the_cycle_keeps_no_memory(harness, kind):
    """Blocks still allocated after a run, a long one against a short one: what the cycle
    keeps per cycle (a list that grows, a record kept) shows as their difference. The free
    lists and caches that a first run fills are filled by a warm-up run first."""
    harness(0.3, f"controller.kind={kind}").run()

    def kept(duration: float) -> int:
        loop = harness(duration, f"controller.kind={kind}")
        gc.collect()
        before = sys.getallocatedblocks()
        loop.run()
        gc.collect()
        return sys.getallocatedblocks() - before

    short, long = kept(1.0), kept(4.0)
    # measured: 40-70 blocks more for the 3000 more cycles (free lists filling, not growth);
    # one block kept in 10 cycles would be 300
    assert long - short < 300, (short, long)
