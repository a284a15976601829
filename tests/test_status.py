"""The status block: the loop's raw snapshot, built into the dict by the service's side."""

from __future__ import annotations

import pickle

import pytest

from hal.drivers import open_link
from hal.rig import Rig
from pneuservo.config.loader import load
from pneuservo.daemon import status
from pneuservo.daemon.drive import Drive
from pneuservo.daemon.stats import LoopStats


@pytest.fixture
def drive_and_rig():
    cfg = load()
    rig = Rig(open_link(cfg, "pc"), cfg.rig)
    rig.configure()
    rig.activate()
    drive = Drive(cfg, cfg.loop.period, rig=rig)
    for k in range(50):
        t = k * cfg.loop.period
        drive.step(t, rig.read(), 0)
    yield drive, rig
    rig.close()


def test_the_snapshot_is_raw_values_and_the_block_names_every_field(drive_and_rig):
    drive, rig = drive_and_rig
    snap = status.snapshot(drive, rig)
    raw = (bool, int, float, str, list, dict, type(None))
    assert all(isinstance(v, raw) for v in snap[0] + snap[1]), snap  # numbers, names, counts: no objects
    stats = LoopStats(0.001)
    stats.record(0, 5000, 1000, 1000, 1000, 0, 0, 0, False)
    d = status.build(pickle.loads(pickle.dumps(snap)), stats)
    assert set(name for name, _ in status.DRIVE) <= set(d)
    assert set(name for name, _ in status.RIG) | set(rig.stats) <= set(d["rig"])
    assert d["state"] == drive.state.value and d["rig"]["x"] == rig.sample.x
    assert d["loop"]["cycles"] == 1 and d["loop"]["wake_max"] == pytest.approx(5e-6)
    assert repr(sorted(drive.status().items())) == repr(sorted((k, d[k]) for k, _ in status.DRIVE))  # nan: repr


def test_the_slot_hands_the_latest_snapshot_across_processes_and_refuses_what_does_not_fit():
    slot = status.Slot.create(4096)
    try:
        reader = status.Slot.attach(slot.name)
        assert reader.read() is None
        for k in range(100):
            assert slot.publish(((k, "enabled"), (0.1,), {"frames": k}), 5.0 + k)
        assert reader.read() == (((99, "enabled"), (0.1,), {"frames": 99}), 104.0)
        assert not slot.publish("x" * 5000, 1.0)
        assert reader.read()[1] == 104.0  # the refused one changed nothing
        reader.close()
    finally:
        slot.close()
