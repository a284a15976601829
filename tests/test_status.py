"""The status block: the loop's raw snapshot, built into the dict by the service's side."""

from __future__ import annotations

import pickle
import struct

import pytest

from hal.drivers import open_link
from hal.rig import Rig
from pneuservo.config.loader import load
from pneuservo.daemon import status
from pneuservo.daemon.commands import make_command
from pneuservo.daemon.drive import Drive
from pneuservo.daemon.supervisor import FaultCode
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


def test_the_snapshot_is_raw_numbers_and_the_block_names_every_field(drive_and_rig):
    drive, rig = drive_and_rig
    numbers, text = status.snapshot(drive, rig)
    assert all(type(v) in (bool, int, float) or isinstance(v, int) for v in numbers), numbers  # no objects
    assert all(isinstance(v, (bool, int, float, str, list, type(None))) for v in text[0] + text[1]), text
    stats = LoopStats(0.001)
    stats.record(0, 5000, 1000, 1000, 1000, 0, 0, 0, False)
    d = status.build((numbers, pickle.loads(pickle.dumps(text))), stats)
    assert set(name for name, _, _ in status.DRIVE if not name.startswith("_")) == set(d) - {"rig", "loop"}
    assert set(name for name, _, _ in status.RIG) | set(rig.stats) | {"refused"} == set(d["rig"])
    assert d["state"] == drive.state.value and d["rig"]["x"] == rig.sample.x and d["rig"]["state"] == "active"
    assert d["rig"]["refused"] == rig.refusals() and d["rig"]["frames"] == rig.stats["frames"] == 50
    assert d["loop"]["cycles"] == 1 and d["loop"]["wake_max"] == pytest.approx(5e-6)
    assert repr(sorted(drive.status().items())) == repr(sorted((k, v) for k, v in d.items() if k not in ("rig", "loop")))


def test_the_text_part_is_taken_only_when_it_may_have_changed(drive_and_rig):
    drive, rig = drive_and_rig
    snap = status.Snapshot(None)
    assert snap.values(drive, rig)[1] is not None  # the first
    drive.step(0.05, rig.read(), 0)
    numbers, text = snap.values(drive, rig)
    assert text is None and numbers[list(status._DRIVE.num_names).index("_t")] == 0.05  # the numbers are new
    drive.command(0.05, make_command("enable"))
    drive.step(0.051, rig.read(), 0)
    numbers, text = snap.values(drive, rig)
    assert text is not None and status.build((numbers, text))["state"] == "enabled"
    assert snap.values(drive, rig)[1] is None
    drive.supervisor.active.add(FaultCode.PRESSURE_FALLBACK)  # an active warning: no state change
    drive.supervisor.record(0.051, FaultCode.PRESSURE_FALLBACK, "test", 1.0)
    assert "pressure_fallback" in status.build(snap.values(drive, rig))["active_faults"]
    rig.stats["new_counter"] = 3  # a counter added later shows up
    assert status.build(snap.values(drive, rig))["rig"]["new_counter"] == 3


def test_the_slot_keeps_the_text_part_while_the_numbers_change():
    slot = status.Slot.create(4096)
    try:
        reader = status.Slot.attach(slot.name)
        pack = struct.Struct("<3d")
        assert slot.publish_numbers(pack, (1, 2.5, float("nan")), ("enabled", [1]), 1.0)
        assert slot.publish_numbers(pack, (2, 3.5, 0.0), None, 2.0)
        (numbers, text), t = reader.read()
        assert numbers == (2.0, 3.5, 0.0) and text == ("enabled", [1]) and t == 2.0
        assert not slot.publish_numbers(struct.Struct("<300d"), (0.0,) * 300, None, 3.0)  # beyond NUMBERS
        assert reader.read()[1] == 2.0
        reader.close()
    finally:
        slot.close()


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


def test_the_snapshot_in_two_halves_carries_the_drive_as_taken_and_the_rig_as_it_is(drive_and_rig):
    drive, rig = drive_and_rig
    snap = status.Snapshot(None)
    t_drive = drive.t
    snap.take_drive(drive)  # one cycle's housekeeping ...
    drive.step(t_drive + 0.001, rig.read(), 0)  # ... the next cycle ...
    numbers, text = snap.rig_values(rig)  # ... the rig's half
    d = status.build((numbers, text))
    assert numbers[list(status._DRIVE.num_names).index("_t")] == t_drive != drive.t
    assert d["rig"]["frames"] == rig.stats["frames"] == 51 and d["state"] == "disabled"
    snap.take_drive(drive)
    assert snap.rig_values(rig)[1] is None  # nothing changed: no text part
    drive.command(drive.t, make_command("enable"))
    snap.take_drive(drive)  # the drive's key changed in its half: the rig's half sends the text
    numbers, text = snap.rig_values(rig)
    assert text is not None and status.build((numbers, text))["state"] == "enabled"
    rig.stats["new_counter"] = 1  # the rig's shape changed: text again
    snap.take_drive(drive)
    assert status.build(snap.rig_values(rig))["rig"]["new_counter"] == 1
