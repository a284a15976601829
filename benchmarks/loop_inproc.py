"""Loop.run in-process on the simulated rig, in simulated time; and the proof that a change
to the loop's speed left its outputs as they were, bit for bit, against another commit.

    python benchmarks/loop_inproc.py --base main~2            # every controller, 3 s each
    python benchmarks/loop_inproc.py --base HEAD~1 --kinds mdsc --seconds 10
    python benchmarks/loop_inproc.py --base main~2 --repeats 5    # and the phases' cost, A/B

``Harness`` builds the loop as run_loop does (open_rig, Drive, the real IPC channels: pipes,
telemetry ring, status slot, shared LoopStats) but without the service process, whose end
stays open here, and with the Simulated timer: the emulated DSP and its plant advance one
period per read, so a run is deterministic (the simulator's seeded noise). It enables the
drive and tracks a 50 mm 1 Hz sine. tests/test_loop.py uses it.

The comparison runs each controller once on the base commit (a temporary git worktree,
PYTHONPATH naming it) and once on this tree, in child processes, and compares every
telemetry field that is not a timing (the measured position, the estimates x1..x3, the
reference, the command u and the applied voltage and valve, MDSC's estimates, the state,
the fault, the mass scale s) as float64 bits; a field only one side records (added or
removed between the commits) is skipped, and the report line names it. Exit 0 if every
record is identical, 1 if not (the first difference is printed). With --repeats N it also runs each side N times more, alternating,
and prints per controller the median over the runs of each phase's median compute time [us]
(Loop.run's own: read, control and write from the telemetry per cycle, the others LoopStats'
p50; warm, since simulated time never sleeps), base -> new and the ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
SINE = "sine:amplitude=0.05,frequency=1"
TIMINGS = ("wake_latency", "t_read", "t_control", "t_write", "overruns")  # not outputs: they differ by run


class Harness:
    """A Loop on the in-process sim, paced by simulated time, enabled and tracking SINE."""

    def __init__(self, duration: float, *sets: str) -> None:
        from pneuservo.config.loader import load
        from pneuservo.daemon import ipc
        from pneuservo.daemon.commands import make_command
        from pneuservo.daemon.drive import Drive
        from pneuservo.daemon.loop import Flags, Loop, open_rig
        from pneuservo.daemon.timer import Simulated, Timer

        cfg = load(None, sets)
        self.rig = open_rig(cfg)
        drive = Drive(cfg, cfg.loop.period, rig=self.rig)
        self.loop_end, self.service_end = ipc.make_channels(cfg)
        self.loop = Loop(cfg, self.rig, drive, self.loop_end, Timer(cfg.loop.period, Simulated()), Flags(),
                         duration)
        self.loop.pending = [make_command("enable"), make_command("trajectory", {"spec": SINE})]

    def run(self) -> int:
        return self.loop.run()

    def records(self) -> np.ndarray:
        """Every telemetry record of the run so far (the ring must hold them all)."""
        ring = self.loop.telemetry
        if ring.head > ring.capacity:
            raise ValueError(f"{ring.head} records, the ring holds {ring.capacity}")
        return ring._view[:ring.head].copy()

    def close(self) -> None:
        self.rig.close()
        self.loop_end.close()
        self.service_end.close()


def child(kind: str, seconds: float, out: str) -> None:
    h = Harness(seconds, f"controller.kind={kind}", f"telemetry.ring_capacity={int(seconds * 1000) + 1024}")
    try:
        h.run()
        rec = h.records()
        s = h.loop.stats.summary()
    finally:
        h.close()
    np.save(out, rec)
    # medians: a mean on a shared machine is its stalls'. read, control and write exactly, from
    # the telemetry; the others are LoopStats' p50 (1 us bins).
    p50 = {k: v["p50"] * 1e6 for k, v in s["phases"].items()} | {"cycle": s["cycle"]["p50"] * 1e6}
    p50.update({k: float(np.median(rec[f"t_{k}"])) * 1e6 for k in ("read", "control", "write")})
    Path(out).with_suffix(".json").write_text(json.dumps(p50))


def _means(runs: list[dict]) -> dict[str, float]:
    return {k: statistics.median(r[k] for r in runs) for k in runs[0]}


def one_sided(a: np.ndarray, b: np.ndarray) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """The fields only a records and those only b does: one the commits between them added or
    removed, which has nothing to be compared with."""
    na, nb = a.dtype.names, b.dtype.names
    return tuple(n for n in na if n not in nb), tuple(n for n in nb if n not in na)


def compare(a: np.ndarray, b: np.ndarray) -> str:
    """'' if every output field both record has the same float64 bits in every record, else the
    first difference (a field only one side has is skipped: one_sided)."""
    if a.shape != b.shape:
        return f"{a.shape[0]} records against {b.shape[0]}"
    skip = set(sum(one_sided(a, b), ()))
    for name in a.dtype.names:
        if name in TIMINGS or name == "seq" or name in skip:
            continue
        diff = np.flatnonzero(a[name].view(np.uint64) != b[name].view(np.uint64))
        if diff.size:
            i = diff[0]
            return (f"{name} differs in {diff.size} of {a.size} records, first at t = {a['t'][i]:.3f} s: "
                    f"{a[name][i]!r} against {b[name][i]!r}")
    return ""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="the loop's outputs, bit for bit, against another commit")
    ap.add_argument("--base", help="the commit to compare against (any git revision)")
    ap.add_argument("--kinds", default="pid,dsc,mdsc,ffopid")
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--repeats", type=int, default=0, help="also time the phases over this many A/B runs")
    ap.add_argument("--child", nargs=3, metavar=("KIND", "SECONDS", "OUT"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        child(args.child[0], float(args.child[1]), args.child[2])
        return 0
    if not args.base:
        ap.error("--base: required")
    sha = subprocess.run(["git", "-C", str(REPO), "rev-parse", args.base], capture_output=True, text=True,
                         check=True).stdout.strip()
    bad = 0
    with tempfile.TemporaryDirectory() as d:
        tree = Path(d) / "base"
        subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(tree), sha],
                       capture_output=True, check=True)
        try:
            for kind in args.kinds.split(","):
                rec: dict = {}
                times: dict = {"base": [], "new": []}
                for r in range(1 + args.repeats):
                    for side in (("base", "new") if r % 2 == 0 else ("new", "base")):
                        out = Path(d) / f"{side}-{kind}.npy"
                        subprocess.run([sys.executable, str(Path(__file__).resolve()), "--child", kind,
                                        str(args.seconds), str(out)], cwd=d, check=True,
                                       env={**os.environ, "PYTHONPATH": str(tree if side == "base" else REPO)})
                        rec.setdefault(side, np.load(out))
                        if r:  # the first pair is the comparison's (and warms the disk cache)
                            times[side].append(json.loads(out.with_suffix(".json").read_text()))
                why = compare(rec["base"], rec["new"])
                bad += bool(why)
                only = [f"{', '.join(names)} only {where}"
                        for names, where in zip(one_sided(rec["base"], rec["new"]), ("on the base", "in this tree"))
                        if names]
                print(f"{kind}: {rec['new'].size} records, "
                      + (f"DIFFERENT: {why}" if why else "every output identical to the last bit")
                      + (f" ({'; '.join(only)}: not compared)" if only else ""))
                if args.repeats:
                    b, n = _means(times["base"]), _means(times["new"])
                    print("  median compute [us], median of " f"{args.repeats} runs each, base -> new (ratio): "
                          + ", ".join(f"{k} {b[k]:.2f} -> {n[k]:.2f} ({n[k] / b[k]:.2f})" for k in b if b[k] > 0))
        finally:
            subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(tree)],
                           capture_output=True, check=False)
    print(f"base {args.base} ({sha[:10]}) against this tree")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
