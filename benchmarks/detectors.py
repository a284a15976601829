"""The sensor-plausibility and oscillation detectors: time to detect, and margin on normal runs.

    python benchmarks/detectors.py            # about 2 minutes: seeds 0-2
    python benchmarks/detectors.py --quick    # seed 0 only

On the in-process rig (emulated DSP, nonlinear plant) in simulated time, each cycle as the
daemon's loop runs it (rig.read -> drive.step -> rig.write or rig.safe):

- detection: a persistent 20 mm position jump (106), a stuck sensor during a ramp, a sine
  and a move (103), and limit cycles from unstable gains set at hold and during a sine
  (405): the time from the cycle of the injection (for a limit cycle, which grows out of the
  noise, from the first cycle u is at a limit toward a reference more than
  safety.oscillation_band away) to the fault record;
- false trips: the normal examples (the docs' sine and chirp, steps, moves, a ramp braked at
  the end position) with every fault they raise, and their margins against each detector:
  the most swings inside one oscillation window (threshold safety.oscillation_swings), the
  longest unchanged reading while the reference travelled safety.stuck_travel (against
  safety.stuck_motion_time), the largest change of the reading in one period (against
  safety.position_jump).

Results are printed and written to benchmarks/detectors.json.
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

from hal.drivers.inproc import open_inproc
from hal.messages import Inject, InjectKind
from hal.rig import Rig
from pneuservo.config.loader import load
from pneuservo.daemon.commands import make_command
from pneuservo.daemon.drive import Drive, DriveState
from pneuservo.daemon.plausibility import OscillationDetector
from pneuservo.errors import RigError
from pneuservo.sim import replace_path

OUT = Path(__file__).with_name("detectors.json")

NORMAL = {
    "sine 50 mm 1 Hz (run)": [("trajectory", {"spec": "sine:amplitude=0.05,frequency=1"})],
    "chirp (docs/run.md)": [("trajectory", {"spec": "chirp:amplitude=0.02,f0=0.5,f1=5,duration=10"})],
    "step +50 mm": [("trajectory", {"spec": "step:height=0.05"})],
    "step -50 mm": [("trajectory", {"spec": "step:height=-0.05"})],
    "move to 0.25 m": [("move", {"position": 0.25})],
    "move to 0.02 m": [("move", {"position": 0.02})],
    "ramp 0.1 m/s to the end position": [("trajectory", {"spec": "ramp:slope=0.1"})],
    # beyond the examples: a fast approach to the stroke's ends, where the default MDSC hunts
    "stress: step -100 mm (to 0.05 m)": [("trajectory", {"spec": "step:height=-0.1"})],
    "stress: move to 0.02 m at 1 m/s": [("move", {"position": 0.02, "vmax": 1.0, "amax": 20.0, "jmax": 2000.0})],
    "stress: move to 0.28 m at 1 m/s": [("move", {"position": 0.28, "vmax": 1.0, "amax": 20.0, "jmax": 2000.0})],
}
DURATION = {"chirp (docs/run.md)": 10.5}
INJECTED = {
    "jump 20 mm (106)": ([], (InjectKind.JUMP, 0.02), None),
    "stuck during ramp 0.05 m/s (103)": ([("trajectory", {"spec": "ramp:slope=0.05"})], (InjectKind.STUCK, 0.0), None),
    "stuck during sine 20 mm 2 Hz (103)": ([("trajectory", {"spec": "sine:amplitude=0.02,frequency=2"})],
                                           (InjectKind.STUCK, 0.0), None),
    "stuck during move (103)": ([("move", {"position": 0.2})], (InjectKind.STUCK, 0.0), None),
    "mdsc k1 = 1e6 at hold (405)": ([], None, {"k1": 1e6}),
    "mdsc k1 = 1e4 at hold (405)": ([], None, {"k1": 1e4}),
    "mdsc k1 = 1e6 on the sine (405)": ([("trajectory", {"spec": "sine:amplitude=0.05,frequency=1"})], None,
                                        {"k1": 1e6}),
}


class SimRig:
    """Rig and drive on the emulated DSP, stepped as the loop steps them."""

    def __init__(self, seed: int) -> None:
        cfg = replace_path(load(), "simulator.seed", seed)
        self.cfg, self.dt = cfg, cfg.loop.period
        self.link = open_inproc(cfg)
        self.rig = Rig(self.link, cfg.rig)
        self.rig.configure()
        self.rig.activate()
        self.drive = Drive(cfg, self.dt, rig=self.rig)
        self.k = 0
        self.log: list[tuple[float, float, float, float, float]] = []  # t, x, x_ref, u_raw, v_ref

    @property
    def t(self) -> float:
        return self.k * self.dt

    def cmd(self, name: str, args: dict) -> None:
        self.drive.command(self.t, make_command(name, args, self.drive.cfg))

    def run(self, seconds: float, stop_on_fault: bool = False) -> None:
        for _ in range(int(round(seconds / self.dt))):
            t = self.t
            self.k += 1
            try:
                s = self.rig.read()
            except RigError as exc:
                self.drive.fault(t, 403, str(exc))
                self.rig.safe()
                continue
            out = self.drive.step(t, s, 0)
            self.rig.write(out.u) if out.active else self.rig.safe()
            self.log.append((t, s.x, out.x_ref, self.drive.u_raw, self.drive.gen.ref.v))
            if stop_on_fault and out.state is DriveState.FAULT:
                return

    def close(self) -> None:
        self.rig.close()


def margins(sim: SimRig, t0: float) -> dict:
    c = sim.cfg.safety
    lim = sim.cfg.controller.limits
    det = OscillationDetector(c.oscillation_band, 16, c.oscillation_window, c.following_error)
    most = 0
    x_prev = None
    dx_max = 0.0
    x_same, since, moved, stuck_age = None, 0.0, 0.0, 0.0
    for t, x, x_ref, u, v_ref in sim.log:
        if t < t0:
            continue
        det.update(t, x_ref - x, u, lim.u_min, lim.u_max, True)
        most = max(most, sum(1 for ti in det.times if t - ti <= c.oscillation_window))
        if x_prev is not None:
            dx_max = max(dx_max, abs(x - x_prev))
        x_prev = x
        if x != x_same:
            x_same, since, moved = x, t, 0.0
        else:
            moved += abs(v_ref) * sim.dt
            if moved >= c.stuck_travel:
                stuck_age = max(stuck_age, t - since)
    return {"swings_in_window_max": most, "swings_threshold": c.oscillation_swings,
            "unchanged_while_moving_max_s": stuck_age, "stuck_motion_time_s": c.stuck_motion_time,
            "reading_step_max_m": dx_max, "position_jump_m": c.position_jump}


def normal(seed: int, label: str, cmds: list) -> dict:
    sim = SimRig(seed)
    try:
        sim.run(0.3)
        sim.cmd("enable", {})
        sim.run(0.3)
        t0 = sim.t
        for name, args in cmds:
            sim.cmd(name, args)
        sim.run(DURATION.get(label, 3.0))
        return {"faults": [int(r.code) for r in sim.drive.faults], **margins(sim, t0)}
    finally:
        sim.close()


def injected(seed: int, cmds: list, inject: tuple | None, gains: dict | None, code: int) -> float | None:
    sim = SimRig(seed)
    try:
        sim.run(0.3)
        sim.cmd("enable", {})
        sim.run(0.3)
        for name, args in cmds:
            sim.cmd(name, args)
        sim.run(0.1)
        t0 = sim.t
        if inject is not None:
            sim.link.send(Inject(inject[0], inject[1]))
        if gains is not None:
            sim.cmd("gains", {"kind": "mdsc", "values": gains, "force": True})
        sim.run(1.0, stop_on_fault=True)
        hits = [r.t for r in sim.drive.faults if r.code == code]
        if gains is not None:  # a limit cycle grows out of the noise: it starts when u first reaches a
            lim, band = sim.cfg.controller.limits, sim.cfg.safety.oscillation_band  # limit toward the reference
            t0 = next((t for t, x, xr, u, _ in sim.log if t >= t0 and u in (lim.u_min, lim.u_max)
                       and u * (xr - x) > 0 and abs(xr - x) > band), t0)
        return hits[0] - t0 if hits else None
    finally:
        sim.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="seed 0 only")
    args = p.parse_args(argv)
    seeds = [0] if args.quick else [0, 1, 2]
    report: dict = {"seeds": seeds, "detection": {}, "normal": {}}
    print(f"{'injection':40s} {'fault after [ms], per seed':>30s}")
    for label, (cmds, inj, gains) in INJECTED.items():
        code = int(label.rsplit("(", 1)[1].rstrip(")"))
        times = [injected(s, cmds, inj, gains, code) for s in seeds]
        found = [t for t in times if t is not None]
        report["detection"][label] = {"times_s": times,
                                      "median_s": statistics.median(found) if found else None}
        print(f"{label:40s} {' '.join('-' if t is None else f'{t * 1e3:6.1f}' for t in times):>30s}")
    print(f"\n{'normal run':34s} {'faults':>12s} {'swings':>7s} {'unchanged ms':>13s} {'step mm':>8s}")
    for label, cmds in NORMAL.items():
        runs = [normal(s, label, cmds) for s in seeds]
        worst = {"faults": sorted({c for r in runs for c in r["faults"]}),
                 "swings_in_window_max": max(r["swings_in_window_max"] for r in runs),
                 "unchanged_while_moving_max_s": max(r["unchanged_while_moving_max_s"] for r in runs),
                 "reading_step_max_m": max(r["reading_step_max_m"] for r in runs)}
        report["normal"][label] = {"worst": worst, "runs": runs}
        print(f"{label:34s} {str(worst['faults']):>12s} {worst['swings_in_window_max']:7d} "
              f"{worst['unchanged_while_moving_max_s'] * 1e3:13.1f} {worst['reading_step_max_m'] * 1e3:8.2f}")
    c = load().safety
    print(f"\nthresholds: {c.oscillation_swings} swings in {c.oscillation_window * 1e3:g} ms, "
          f"unchanged {c.stuck_motion_time * 1e3:g} ms over {c.stuck_travel * 1e3:g} mm of reference travel, "
          f"{c.position_jump * 1e3:g} mm per period")
    OUT.write_text(json.dumps(report, indent=1) + "\n")
    print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
