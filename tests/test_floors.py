"""Issue 10's floors as `pneuservo paper` claims (pneuservo.paper.floor_claims), and the sum of
trajectories their scenarios use (a move with a sine on it)."""

from __future__ import annotations

import math

import pytest

from pneuservo import paper, trajectory
from pneuservo.errors import CommandError


def test_a_sum_of_trajectories_adds_every_derivative_and_parses_back():
    s = trajectory.parse("move:distance=0.1,vmax=0.2,amax=2,jmax=50 + sine:amplitude=0.02,frequency=1")
    m, w = trajectory.parse("move:distance=0.1,vmax=0.2,amax=2,jmax=50"), trajectory.parse(SINE)
    for t in (0.0, 0.3, 1.7, 3.2):
        a, b, c = s.sample(t), m.sample(t), w.sample(t)
        assert (a.x, a.v, a.a, a.j) == pytest.approx((b.x + c.x, b.v + c.v, b.a + c.a, b.j + c.j), abs=1e-15)
    assert trajectory.parse(s.to_spec()).sample(1.7) == s.sample(1.7)
    with pytest.raises(CommandError, match="unknown kind 'sin'"):
        trajectory.parse("step:height=0.01 + sin:amplitude=0.01")


SINE = "sine:amplitude=0.02,frequency=1"


def _metrics(**kw) -> dict:
    base = dict(rms_error=1e-4, max_error=2e-4, overshoot=None, settling_time=None, steady_state_error=1e-5,
                effort=1e5, valve_switchings=0, switchings_per_s=0.0)
    return {**base, **kw}


def test_floor_claims_take_the_worst_seed_and_the_spread_across_the_stroke():
    runs = {}
    for case, ctrls in paper.FLOOR_CASES:
        for ctrl in ctrls:
            runs[(case.label, ctrl)] = [_metrics(rms_error=(8e-4 if ctrl == "dsc" else 1.5e-4),
                                                 steady_state_error=(1e-4 if ctrl == "dsc" else 1e-5))
                                        for _ in paper.SEEDS]
    # one bad seed about 250 mm: the spread claim sees it, the others do not
    runs[("20 mm 1 Hz sine about 250 mm", "mdsc")][3] = _metrics(rms_error=3e-4)
    # stiction holds the piston under both laws: 0 / 0 is not a failure
    for ctrl in ("dsc", "mdsc"):
        runs[("Fw held at the enable position", ctrl)] = [_metrics(steady_state_error=0.0)] * len(paper.SEEDS)
    claims = {c.text: c for c in paper.floor_claims(runs)}
    spread = next(c for t, c in claims.items() if t.startswith("anywhere in the stroke"))
    assert spread.value == pytest.approx(2.0) and not spread.holds
    assert all(c.holds for t, c in claims.items() if t.startswith("load"))
    assert len(paper.floor_jobs()) == sum(len(c) for _, c in paper.FLOOR_CASES) * len(paper.SEEDS)
    assert all(math.isfinite(c.value) for c in claims.values())
