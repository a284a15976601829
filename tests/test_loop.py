"""Loop.run in-process on the simulated rig (benchmarks/loop_inproc.Harness: as run_loop builds
it, without the service process, in simulated time): the per-cycle path's figures and memory."""

from __future__ import annotations

import gc
import math
import sys

import numpy as np
import pytest
from conftest import REPO

sys.path.insert(0, str(REPO / "benchmarks"))
from loop_inproc import Harness

from pneuservo.daemon.drive import DriveState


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


def test_the_outputs_comparison_sees_one_ulp(harness):
    from loop_inproc import compare

    a, _ = records_of(duration=0.2)
    b = a.copy()
    assert compare(a, b) == ""
    b["wake_latency"][5] += 1e-6  # a timing, not an output
    assert compare(a, b) == ""
    b["u"][100] = np.nextafter(b["u"][100], np.inf)
    assert compare(a, b).startswith("u differs in 1 of")


def test_the_outputs_comparison_skips_a_field_only_one_side_records():
    """A field the change adds (or removes) has nothing to be compared with: the rest still is."""
    from numpy.lib import recfunctions as rfn

    from loop_inproc import compare, one_sided

    a, _ = records_of(duration=0.2)
    b = rfn.drop_fields(a, "D", usemask=False)
    assert one_sided(a, b) == (("D",), ()) and one_sided(b, a) == ((), ("D",))
    assert compare(a, b) == "" and compare(b, a) == ""
    b["u"][100] = np.nextafter(b["u"][100], np.inf)
    assert compare(a, b).startswith("u differs in 1 of")


def records_of(*sets: str, duration: float = 1.0) -> tuple[np.ndarray, object]:
    h = Harness(duration, "controller.kind=mdsc", *sets)
    try:
        h.run()
        return h.records(), h.loop.drive
    finally:
        h.close()


def test_the_record_s_is_the_pressure_estimate_s_of_each_cycle():
    """The mass scale s in every record is the one the pressure estimate reached in that cycle:
    the estimator replayed on the record's own inputs (the position, the u applied the cycle
    before, the pressures) from the enable on gives x1 and s bit for bit."""
    from pneuservo.estimator import PressureEstimator

    rec, drive = records_of()
    k0 = int(np.flatnonzero(rec["state"] == 2)[0])  # the enable runs after cycle k0 - 1's record
    assert k0 >= 1 and np.unique(rec["s"][k0:]).size > 100  # s learns along the sine
    est = PressureEstimator.from_config(drive.cfg)
    est.reset(rec["x"][k0 - 1], 0.0)  # as the enable: at the measured position
    x1, s = np.empty(rec.size - k0), np.empty(rec.size - k0)
    for i, k in enumerate(range(k0, rec.size)):
        x1[i] = est.update(drive.dt, rec["x"][k], rec["u"][k - 1], rec["p1"][k], rec["p2"][k])[0]
        s[i] = est.s
    assert np.array_equal(x1, rec["x1"][k0:]) and np.array_equal(s, rec["s"][k0:])
    assert rec["s"][-1] == drive.estimator.s == drive.status()["s"]
    est_now = drive.controller.estimates()  # MDSC's, in the same record
    assert {k: rec[k][-1] for k in est_now} == est_now


def test_the_record_s_is_nan_with_the_position_only_estimate():
    rec, drive = records_of("estimator.kind=kalman")
    assert np.isnan(rec["s"]).all() and math.isnan(drive.status()["s"])
    assert np.isfinite(rec["beta"]).all()  # MDSC's estimates are there: only s has no source
