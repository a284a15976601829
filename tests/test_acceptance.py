"""The control-core issue's floors, on the default config, from the same scenarios as the report."""

from __future__ import annotations

import pytest

from pneuservo import config, metrics, paper, sim


class LazyTable(dict):
    """Metrics keyed (figure, case, controller, plant, feedback), each run only when asked for."""

    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        self.jobs = {(j.figure, j.case.label, j.scenario.controller, j.scenario.plant, j.scenario.feedback): j
                     for j in paper.jobs()}

    def __missing__(self, key):
        job = self.jobs[key]
        d = sim.run(self.cfg, job.scenario).data
        value = metrics.compute(d["t"], d["x_ref"], d["x_true"], d["u"], job.case.eval_from).as_dict()
        self[key] = value
        return value


@pytest.fixture(scope="module")
def claims() -> list[paper.Claim]:
    return paper.claims(LazyTable(config.load()))


@pytest.mark.parametrize("index", range(11))
def test_claim_holds(claims, index):
    claim = claims[index]
    assert claim.holds, f"{claim.text}: {claim.value:.4g} vs bound {claim.bound:g}"


def test_claims_are_all_checked(claims):
    assert len(claims) == 11
