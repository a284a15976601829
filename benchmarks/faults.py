"""The fault report: every fault code provoked on the emulated DSP, in process and over the bus,
and the attacks of issue 11, each against its stated bound.

    python -m benchmarks.faults --out DIR            # DIR/faults.md and DIR/faults.json, a few minutes
    python -m benchmarks.faults --out DIR --quick    # a few codes and one attack (the harness's own test)

In process (this module): the loop's cycle (read, drive.step, write or safe; as
pneuservo.daemon.loop.Loop.run orders it) on the in-process emulated DSP in simulated time,
one fresh rig per trial (benchmarks/fault_trials.py). Every time is on the DSP's clock and
measured from the tick the DSP recorded for the injection: to the fault record, to the first
safe output the loop wrote, and to the DSP's outputs safe (its state SAFE, FAULT or BOOT).
Then, for AFTER_SAFE more seconds, what the safe output does to the piston (the emulated
DSP's true position and speed): its travel, its peak speed, and whether it reaches an end
of the stroke and how fast. The safe output exhausts one chamber through the valve at once
and the other only as the regulator's set pressure falls: what that chamber still holds
drives the piston (docs/daemon.md, "Fault levels").

Over the bus (benchmarks/faults_bus.py, run inside a private network namespace): `pneuservo
sim-plant` and `pneuservo run` as their own processes on udp_multicast, the injections sent
on the bus, times on CLOCK_MONOTONIC from sim-plant's event log and the daemon's fault
history; then the attacks (benchmarks/fault_attacks.py) against a quiet run of the same length.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

from benchmarks.fault_trials import TRIALS, Row, Trial, code_name, defined, safe_bound, uncovered
from hal.drivers.inproc import open_inproc
from hal.messages import CommandFrame, Inject, InjectKind, Valve
from hal.rig import Rig, RigState
from pneuservo.config.loader import load
from pneuservo.config.schema import Config
from pneuservo.daemon.commands import make_command
from pneuservo.daemon.drive import Drive
from pneuservo.daemon.supervisor import FaultCode
from pneuservo.errors import CommandError, RigError

REPO = Path(__file__).resolve().parent.parent
QUICK = ("silence", "overpressure", "command_loss")  # the --quick trials
SAFE_STATES = ("state SAFE", "state FAULT", "state BOOT")
AFTER_SAFE = 1.0  # [s] watched after a trial's own time, the outputs safe, for the piston's motion


class Stepped:
    """The loop's cycle on a fresh in-process rig, in simulated time (see the module docstring)."""

    def __init__(self, cfg: Config, seed: int = 0) -> None:
        self.cfg, self.dt = cfg, cfg.loop.period
        self.link = open_inproc(cfg, seed=seed)
        self.dsp = self.link.dsp
        self.rig = Rig(self.link, cfg.rig)
        self.rig.configure()
        self.rig.activate()
        self.drive = Drive(cfg, self.dt, rig=self.rig)
        self.k = 0
        self.overruns = 0
        self.log: list[tuple[float, bool]] = []  # (DSP time of the cycle, safe output written)
        self.motion: list[tuple[float, float]] = []  # the piston's true (x [m], v [m/s]) at each cycle's start

    def cycle(self):
        t = self.k * self.dt
        self.k += 1
        rig, drive = self.rig, self.drive
        self.motion.append(self.dsp.plant.states[:2])
        try:
            s = rig.read()
        except RigError as exc:  # as the daemon's loop: a BusFault carries its own code (209, 210)
            s = rig.sample
            drive.fault(t, getattr(exc, "code", FaultCode.RIG_ERROR), str(exc), getattr(exc, "value", s.age))
            rig.safe()
        if s.fresh and rig.state == RigState.INACTIVE:
            rig.activate()
        out = drive.step(t, s, self.overruns)
        active = out.active and rig.state == RigState.ACTIVE
        if active:
            try:
                rig.write(out.u)
            except CommandError as exc:
                drive.fault(t, FaultCode.NOT_FINITE, str(exc), out.u)
                rig.safe()
                active = False
        else:
            rig.safe()
        self.log.append((t + self.dt, not active))  # the DSP takes this cycle's command in period t + dt
        return out

    def run(self, seconds: float, until=None) -> None:
        for _ in range(round(seconds / self.dt)):
            out = self.cycle()
            if until is not None and until(out):
                return

    def cmd(self, name: str, args: dict | None = None) -> dict:
        return self.drive.command(self.k * self.dt, make_command(name, args or {}))

    def close(self) -> None:
        self.rig.close()


def setup(b: Stepped, trial: Trial) -> None:
    b.run(0.05)
    b.cmd("enable")
    b.run(0.3)
    if trial.setup == "near_end":
        b.cmd("move", {"position": b.cfg.safety.x_max - 0.01})
        b.run(3.0, until=lambda o: o.motion_done)
        b.run(0.2)
    elif trial.setup:
        b.cmd("trajectory", {"spec": trial.setup})
        b.run(0.3)


def provoke(b: Stepped, trial: Trial) -> tuple[float, str]:
    """Start the trial's fault; (its time on the DSP's clock, a note)."""
    verb, *args = trial.action
    note = ""
    if verb == "inject":
        kind, magnitude, duration = args
        if kind == InjectKind.OVERPRESSURE and magnitude < 0:
            magnitude = 1.1 * b.cfg.rig.overpressure
        b.link.send(Inject(kind, magnitude, duration))
    elif verb == "force":
        newton, hz = args
        b.link.send(Inject(InjectKind.SINE, newton, 0.0, hz) if hz else Inject(InjectKind.STEP, newton))
    elif verb == "command":
        name, cargs = args
        t0 = b.dsp.t
        try:
            b.cmd(name, cargs)
        except CommandError as exc:
            return t0, f"refused: {exc}"
        return t0, ""
    elif verb == "reject":  # a command the DSP's range check refuses, on the PC's own link
        b.link.send(CommandFrame(0, b.cfg.rig.regulator.v_max * 1.2, Valve.A))
        return b.dsp.t, "a 12 V command on the PC's own link"
    elif verb in ("nan", "raise"):
        ctrl = b.drive.controller

        def broken(*_a, **_k):
            if verb == "raise":
                raise ZeroDivisionError("broken law (provoked)")
            return math.nan
        ctrl.update = broken  # a software fault in the control law, from the next cycle
        return b.dsp.t, "a control law whose update " + ("raises" if verb == "raise" else "returns NaN")
    elif verb == "gains":
        kind, values = args
        t0 = b.dsp.t
        try:
            b.cmd("gains", {"kind": kind, "values": values})
        except CommandError as exc:
            try:
                b.cmd("gains", {"kind": kind, "values": values, "force": True})
                note = f"forced past: {exc}"
            except CommandError as exc2:
                return t0, f"refused: {exc2}"
        return t0, note
    elif verb == "overruns":
        return b.dsp.t, ""
    elif verb == "tx_fail":  # the PC's transmitter fails: a CAN controller whose frames nobody acknowledges
        seconds, = args
        real, t_end = b.link._send_raw, b.dsp.t + seconds

        def failing(unit):
            if b.dsp.t < t_end:
                raise OSError("no acknowledgement: the transmitter is failing (provoked)")
            real(unit)
        b.link._send_raw = failing
        return b.dsp.t, f"every send of the PC's link fails for {seconds:g} s"
    return b.dsp.events[-1][0] * b.dt, note


def run_trial(cfg: Config, trial: Trial) -> list[Row]:
    b = Stepped(cfg)
    try:
        setup(b, trial)
        t_inj, note = provoke(b, trial)
        n_before = len(b.drive.faults)
        if trial.action[0] == "overruns":
            n, gap = trial.action[1], trial.action[2]
            every = max(1, round(gap / b.dt))
            for i in range(n * every):
                if i % every == 0:
                    b.overruns += 1
                b.cycle()
        b.run(trial.run)
        records = b.drive.faults[n_before:]
        written = next((t - t_inj for t, safe in b.log if safe and t > t_inj), None)
        dsp_safe = next((tick * b.dt - t_inj for tick, what in b.dsp.events
                         if what in SAFE_STATES and tick * b.dt >= t_inj), None)
        rows = rows_for(cfg, trial, "in process", records, lambda r: r.t + b.dt - t_inj, written, dsp_safe, note)
        if written is not None and any(r.level in ("disable", "stop") for r in rows):
            b.run(AFTER_SAFE)
            after = motion_after(b, t_inj + written)
            if trial.action[0] == "force":  # not the safe output's doing alone
                after["note"] = f"the trial's {abs(trial.action[1]):g} N load acts throughout"
            for r in rows:
                r.extra["after_safe"] = after
        return rows
    finally:
        b.close()


def motion_after(b: Stepped, t_safe: float) -> dict:
    """The piston from the first safe output on: where it was, how far and fast it went, and
    whether it reached an end of the stroke (the speed there: the largest in the 5 ms before)."""
    k0 = next(k for k, (t, _) in enumerate(b.log) if t >= t_safe)
    xs = [x for x, _ in b.motion[k0:]]
    vs = [abs(v) for _, v in b.motion[k0:]]
    L = b.cfg.simulator.nonlinear.cylinder.stroke
    hit = next((k for k, x in enumerate(xs) if x <= 0.0 or x >= L), None)
    return {"x_safe": round(xs[0], 5), "travel": round(max(abs(x - xs[0]) for x in xs), 5),
            "v_peak": round(max(vs), 3), "seconds": round(len(xs) * b.dt, 3),
            "end_stop": None if hit is None else ("x = 0" if xs[hit] <= 0.0 else f"x = {L:g} m"),
            "end_stop_after": None if hit is None else round(hit * b.dt, 4),
            "end_stop_speed": None if hit is None else round(max(vs[max(0, hit - 5):hit + 1]), 3)}


def rows_for(cfg: Config, trial: Trial, where: str, records, since, written, dsp_safe, note: str) -> list[Row]:
    """One row per code of the trial from the fault records after the injection."""
    rows = []
    for code, bound_fn in trial.codes.items():
        bound, source = bound_fn(cfg)
        rec = next((r for r in records if int(r.code) == int(code)), None)
        row = Row(int(code), code_name(code), trial.name, where, bound, source, note=note)
        if rec is not None:
            row.level = rec.level.value if hasattr(rec.level, "value") else str(rec.level)
            row.fault = round(since(rec), 6)
            row.safe_bound = safe_bound(cfg, bound, row.level)
            if row.level != "warning":
                row.safe_written = None if written is None else round(written, 6)
                row.dsp_safe = None if dsp_safe is None else round(dsp_safe, 6)
                if dsp_safe is None:
                    row.note = "; ".join(x for x in (row.note, f"no safe output within the {trial.run:g} s watched") if x)
        else:
            seen = ", ".join(sorted({code_name(int(r.code)) for r in records})) or "none"
            why = "not raised" if defined(code) else "the code is not defined on this commit"
            row.note = "; ".join(x for x in (row.note, f"{why} (faults raised: {seen})") if x)
        rows.append(row)
    return rows


def in_process(cfg: Config, names: tuple[str, ...] | None, log) -> list[Row]:
    rows: list[Row] = []
    for trial in TRIALS:
        if names is not None and trial.name not in names or not trial.inproc:
            continue
        log(f"faults: in process: {trial.name}")
        rows.extend(run_trial(cfg, trial))
    return rows


def missing_rows() -> list[Row]:
    return [Row(int(c), c.name.lower(), "-", "-", None, "", note="no trial provokes this code yet")
            for c in uncovered()]


# -- the report -----------------------------------------------------------------------------

OK = {True: "yes", False: "**no**", None: "n/a"}


def _ms(v) -> str:
    return "-" if v is None else f"{v * 1e3:.1f}"


def render(report: dict) -> str:
    h = report["header"]
    out = ["# Fault report", "",
           f"{h['date']}, commit {h['commit']}, load average {h['loadavg']}, `{h['command']}`.", "",
           "Times in ms from the injection (the tick the emulated DSP recorded for it) to the fault record, "
           "to the safe output (in process: the cycle that wrote it; over the bus: the DSP receiving the "
           "first safe request) and to the DSP's outputs safe (its state SAFE, FAULT or BOOT). The safe "
           "output's bound is the fault's plus one period (level disable) or plus the quick stop from "
           "the trial's motion and its hold until the piston is still, at most drive.stop_timeout "
           "(level stop). A row is ok when the fault came within its bound and, "
           "unless it is a warning, the DSP was safe within the safe bound. Over the bus the loop stamps "
           "a fault with its cycle's deadline, which can be up to one period before the DSP's stamp of "
           "the frame it read (two processes, two 1 ms grids): the bus figures are good to about 1 ms.", "",
           "| code | name | trial | where | level | fault | bound | safe written | DSP safe | safe bound | ok | bound from / note |",
           "|---:|---|---|---|---|---:|---:|---:|---:|---:|---|---|"]
    for r in report["faults"]:
        text = r["source"] + (f"; {r['note']}" if r["note"] else "")
        out.append(f"| {r['code']} | {r['name']} | {r['trial']} | {r['where']} | {r['level'] or '-'} | "
                   f"{_ms(r['fault'])} | {_ms(r['bound'])} | {_ms(r['safe_written'])} | {_ms(r['dsp_safe'])} | "
                   f"{_ms(r['safe_bound'])} | {OK[r['ok']]} | {text} |")
    attacks = report.get("attacks")
    if attacks:
        out += ["", "## Attacks (over the bus)", "",
                "Each attack runs for the same time as the quiet run, the drive tracking the same sine. "
                "Refused: frames (or requests) the receiver refused, from its counters. Applied: attack "
                "frames that changed the DSP's outputs (must be 0). Overruns and the tracking error "
                "from the daemon's own summary and recording.", "",
                "| run | sent | refused | refused by reason | applied | max tracking error [mm] | overruns | faults | note |",
                "|---|---:|---:|---|---:|---:|---:|---|---|"]
        for a in attacks:
            by = "; ".join(f"{side}: " + ", ".join(f"{k} {v}" for k, v in r.items())
                           for side, r in (a.get("refused_by") or {}).items() if r) or "-"
            applied = a.get("applied")
            out.append(f"| {a['name']} | {a.get('sent', '-')} | {a.get('refused', '-')} | {by} | "
                       f"{'-' if applied is None else applied} | "
                       f"{a['max_error_mm'] if a.get('max_error_mm') is not None else '-'} | "
                       f"{a.get('overruns', '-')} | {', '.join(a.get('faults', [])) or '-'} | {a.get('note', '')} |")
    bus = report.get("bus_error")
    if bus:
        out += ["", f"The bus part did not complete: {bus}"]
    rows = [r for r in report["faults"] if r["ok"] is not None]
    short = [f"{r['code']} {r['where']}" for r in rows if not r["ok"]]
    out += ["", f"{len(rows) - len(short)} of {len(rows)} rows within their bounds"
            + (f"; not: {', '.join(short)}." if short else ".")]
    out += after_safe_table(report["faults"])
    return "\n".join(out) + "\n"


def after_safe_table(rows: list[dict]) -> list[str]:
    seen: dict[str, dict] = {}
    for r in rows:
        if r.get("after_safe") and r["trial"] not in seen:
            seen[r["trial"]] = {**r["after_safe"], "codes": [c["code"] for c in rows
                                                           if c["trial"] == r["trial"] and c["where"] == r["where"]]}
    if not seen:
        return []
    out = ["", "## The piston after the safe output (in process)", "",
           f"From the first safe output for {AFTER_SAFE:g} s after the trial's own time (the drive stays "
           "faulted or disabled), the emulated DSP's true position and speed. The safe output exhausts "
           "one chamber through the valve at once and the other only as the regulator's set pressure "
           "falls (its lag): what that chamber holds moves the piston, towards the end the safe valve "
           "position exhausts away from. End stop: the first sample at an end of the stroke, and the "
           "largest speed in the 5 ms before it. Reported, not bounded.", "",
           "| trial | codes | x at the safe output [mm] | travel [mm] | peak speed [m/s] | end stop | after [ms] | at [m/s] | note |",
           "|---|---|---:|---:|---:|---|---:|---:|---|"]
    for name, a in seen.items():
        speed = "-" if a["end_stop_speed"] is None else f"{a['end_stop_speed']:.2f}"
        out.append(f"| {name} | {', '.join(map(str, a['codes']))} | {a['x_safe'] * 1e3:.1f} | {a['travel'] * 1e3:.1f} | "
                   f"{a['v_peak']:.2f} | {a['end_stop'] or 'no'} | {_ms(a['end_stop_after'])} | {speed} | {a.get('note', '')} |")
    return out


def header(argv: list[str]) -> dict:
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout.strip()
    dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO, capture_output=True,
                           text=True).stdout.strip()
    return {"date": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"), "commit": commit + ("+dirty" if dirty else ""),
            "command": " ".join(["python -m benchmarks.faults", *argv]),
            "loadavg": " ".join(f"{v:.2f}" for v in os.getloadavg())}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(prog="python -m benchmarks.faults", description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--config", metavar="FILE")
    p.add_argument("--quick", action="store_true", help="a few codes and one attack")
    p.add_argument("--no-bus", action="store_true", help="in process only")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = load(args.config)

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    t0 = time.monotonic()
    names = QUICK if args.quick else None
    report: dict = {"header": header(argv), "faults": in_process(cfg, names, log)}
    if not args.no_bus:
        from benchmarks.faults_bus import over_bus
        try:
            bus = over_bus(args.config, names, quick=args.quick, log=log)
            report["faults"] += bus["faults"]
            report["attacks"] = bus["attacks"]
        except Exception as exc:  # noqa: BLE001 - the in-process part still reports
            report["bus_error"] = f"{type(exc).__name__}: {exc}"
    if not args.quick:
        report["faults"] += missing_rows()
    report["faults"] = [r.as_dict() if isinstance(r, Row) else r for r in report["faults"]]
    report["header"]["runtime_s"] = round(time.monotonic() - t0, 1)
    (out / "faults.json").write_text(json.dumps(report, indent=1) + "\n")
    (out / "faults.md").write_text(render(report))
    log(f"faults: wrote {out / 'faults.md'} and {out / 'faults.json'} in {report['header']['runtime_s']} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
