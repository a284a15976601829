"""Vectorised batch simulation: N closed loops (parameter sets and/or scenarios) stepped together.

    from pneuservo import batch
    res = batch.run(cfg, Scenario(controller="dsc", duration=2.0),
                    params={"simulator.nonlinear.coulomb": np.linspace(4, 16, 100)})
    m = res.metrics()            # arrays (N,), the values pneuservo.metrics.compute gives per column
    res["x_true"][:, 3]          # (n_steps, N) signals

Column i is the scalar ``pneuservo.sim.run`` of its own config, computed with numpy on arrays
of shape (N,). The plant, controller and estimator equations exist twice on purpose: in plain
floats for the 1 kHz loop (pneuservo.plant, pneuservo.control, pneuservo.estimator) and as
arrays here; tests/test_batch.py runs both on the same loops and fails when they drift apart.
"""

from pneuservo.batch.metrics import BatchMetrics, compute
from pneuservo.batch.run import RECORD, BatchRun, columns, run

__all__ = ["BatchMetrics", "BatchRun", "RECORD", "columns", "compute", "run"]
