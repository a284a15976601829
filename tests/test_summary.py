"""The run's final figures (pneuservo.daemon.summary): the valve's rate is per second enabled."""

from __future__ import annotations

from pneuservo.daemon.summary import RunFigures, human


def test_the_valve_rate_is_per_second_enabled_not_per_second_of_the_run():
    """A run of 100 s disabled and 10 s enabled with 40 switchings: 4 a second, not 0.36 (the
    rate was divided by the whole run's time, so a long disabled stretch hid any chatter)."""
    f = RunFigures(0.001)
    for _ in range(100_000):
        f.cycle(False, 0.0)
    for k in range(10_000):
        f.cycle(True, 1e-4 if k % 2 else -1e-4)
    tr = f.as_dict(40)
    assert tr["enabled_time"] == 10.0 and tr["valve_switches_per_s"] == 4.0 and abs(tr["rms_error"] - 1e-4) < 1e-12
    assert "valve: 40 switchings, 4 a second enabled" in human({"tracking": tr})


def test_a_run_never_enabled_has_no_valve_rate():
    f = RunFigures(0.001)
    f.cycle(False, 0.0)
    tr = f.as_dict(0)
    assert tr["valve_switches_per_s"] is None and tr["rms_error"] is None
    text = human({"tracking": tr})
    assert "  tracking: the drive was never enabled" in text and "valve" not in text
