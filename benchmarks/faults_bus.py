"""The fault report over the bus: `pneuservo sim-plant` and `pneuservo run` as their own
processes on python-can's udp_multicast, inside a private network namespace (hal.bench.netns).

``over_bus()`` (called by benchmarks/faults.py) creates the namespace and runs this module in
it as a worker (``python -m benchmarks.faults_bus WORKDIR GROUP OPTIONS-JSON``), which prints
one JSON object. The worker starts one sim-plant + daemon pair (``Pair``) for the fault trials
of benchmarks/fault_trials.py, provoked one after another (injections given to sim-plant on
its stdin, the bench's own hand on the DSP: the bus's E2E refuses a second sender; reset-fault
and enable between them), then one pair per attack
(benchmarks/fault_attacks.py) and one quiet pair, each run the same way.

Times are CLOCK_MONOTONIC, one clock for every process of the machine: the injection, the
DSP receiving the first safe request and the DSP's outputs safe from sim-plant's event log
(``--events``), the fault from the daemon's fault history (loop time) plus the loop's t0
(its 'ready' log event).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

from benchmarks.fault_trials import TRIALS, Row, Trial, code_name
from benchmarks.faults import SAFE_STATES, rows_for
from hal.messages import Inject, InjectKind
from pneuservo.cli.busargs import apply_bus_arguments
from pneuservo.cli.ctl import Client
from pneuservo.config.loader import load
from pneuservo.daemon.supervisor import FaultLevel
from pneuservo.errors import CommandError

REPO = Path(__file__).resolve().parent.parent
PNEUSERVO = [sys.executable, "-m", "pneuservo.cli.main"]
RT_PLANT = ["--realtime", "70"] if os.geteuid() == 0 else []  # below the loop's, as the bench tests run it


def _die_with_parent() -> None:
    """In the child before exec: SIGTERM when the worker dies (PR_SET_PDEATHSIG), so that no
    1 kHz process outlives a worker that was killed."""
    import ctypes

    ctypes.CDLL(None).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG = 1


def read_json_lines(path: Path) -> list[dict]:
    out = []
    if path.exists():
        for line in path.read_text().splitlines():
            if line.startswith("{"):
                try:
                    out.append(json.loads(line))
                except ValueError:
                    pass
    return out


def last_json(text: str) -> dict:
    for line in reversed(text.strip().splitlines()):
        if line.startswith("{"):
            return json.loads(line)
    return {}


class Pair:
    """sim-plant and the daemon on udp_multicast ``group`` in this namespace, ``run_args`` for `run`."""

    def __init__(self, work: Path, group: str, cfg_args: list[str], run_args: list[str], tag: str,
                 dsp_args: tuple[str, ...] | list[str] = ()) -> None:
        work.mkdir(parents=True, exist_ok=True)
        self.work, self.tag, self.group = work, tag, group
        self.events = work / f"{tag}-dsp-events.jsonl"
        self.sock = work / f"{tag}.sock"
        self.run_log = work / f"{tag}-run.log"
        bus = ["-i", "udp_multicast", "-c", group]
        self.dsp = subprocess.Popen(PNEUSERVO + ["sim-plant", *bus, *RT_PLANT, "--events", str(self.events),
                                                 "--inject-stdin", *dsp_args, *cfg_args],
                                    cwd=REPO, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                    stderr=open(work / f"{tag}-dsp.log", "w"), text=True, preexec_fn=_die_with_parent)
        # its own state directory: the provoked faults stay out of the user's fault history
        self.run = subprocess.Popen(PNEUSERVO + ["run", *bus, "--socket", str(self.sock), *cfg_args,
                                                 "--set", f"daemon.state_directory={work}", *run_args],
                                    cwd=REPO, preexec_fn=_die_with_parent, stdout=subprocess.PIPE, stderr=open(self.run_log, "w"), text=True)
        self.client: Client | None = None
        try:
            self.t0 = self._wait_ready()
        except BaseException:
            self.close()  # never leave a 1 kHz process behind
            raise

    def _wait_ready(self, timeout: float = 120.0) -> float:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.run.poll() is not None:
                raise RuntimeError(f"{self.tag}: the daemon exited ({self.run.returncode}): "
                                   f"{self.run_log.read_text()[-500:]}")
            ready = [e for e in read_json_lines(self.run_log) if e.get("event") == "ready"]
            if ready and self.sock.exists():
                self.client = Client(self.sock, 5.0)
                return float(ready[0]["t0"])
            time.sleep(0.05)
        raise RuntimeError(f"{self.tag}: the daemon was not ready within {timeout} s")

    def inject(self, inj: Inject) -> None:
        self.dsp.stdin.write(f"{InjectKind(inj.kind).name}:{inj.magnitude!r}:{inj.duration!r}:{inj.frequency!r}\n")
        self.dsp.stdin.flush()

    def req(self, name: str, args: dict | None = None) -> dict:
        reply, _ = self.client.request(name, args)
        return reply

    def dsp_events(self, after: float) -> list[dict]:
        return [e for e in read_json_lines(self.events) if e["t"] >= after]

    def close(self) -> tuple[dict, dict]:
        """Stop both (SIGTERM); their JSON summaries (the daemon's, the DSP's)."""
        if self.client is not None:
            self.client.sock.close()
        summaries = []
        for proc in (self.run, self.dsp):
            if proc.stdin is not None:
                proc.stdin.close()
                proc.stdin = None
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
            try:
                out, _ = proc.communicate(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                out, _ = proc.communicate()
            summaries.append(last_json(out or ""))
        return summaries[0], summaries[1]


def settle(pair: Pair, trial: Trial) -> None:
    """Drive enabled (and still so 0.3 s later) and in the trial's motion, whatever the last
    trial left; raises OSError when it cannot be enabled within 15 s. A trial that needs a fresh
    enable (``reenable``: the pressure fallback holds until one) is disabled first."""
    if trial.reenable:
        pair.req("disable")
    deadline = time.monotonic() + 15.0
    enabled_since = None
    st: dict = {}
    why = ""
    while time.monotonic() < deadline:
        st = pair.req("status").get("result") or {}
        if st.get("state") == "enabled":
            enabled_since = enabled_since or time.monotonic()
            if time.monotonic() - enabled_since >= 0.3:
                break
        else:
            enabled_since = None
            x, lim = (st.get("rig") or {}).get("x"), load().safety  # the measured position
            if isinstance(x, float) and not lim.x_min + 0.01 <= x <= lim.x_max - 0.01:
                # left at an end by the last trial: the bench pushes the rod back in (enable is
                # refused outside the end positions), 80 N pulses of 50 ms with the outputs safe
                pair.inject(Inject(InjectKind.STEP, 80.0 if x > 0.5 * (lim.x_min + lim.x_max) else -80.0, 0.05))
                time.sleep(0.3)
                continue
            if st.get("state") in ("fault", "disabled"):
                pair.req("reset-fault")
                time.sleep(0.15)  # the DSP's next status shows the reset
                why = pair.req("enable").get("error") or why
        time.sleep(0.1)
    else:
        raise OSError(f"could not enable the drive within 15 s (state {st.get('state')}, "
                      f"active faults {st.get('active_faults')}, x {st.get('x')}): {why}")
    if trial.setup == "near_end":
        cfg = load()
        pair.req("move", {"position": cfg.safety.x_max - 0.01})
        time.sleep(1.5)
    elif trial.setup:
        pair.req("trajectory", {"spec": trial.setup})
        time.sleep(0.3)


def _inject_time(pair: Pair, kind: InjectKind, after: float, timeout: float = 2.0) -> float | None:
    name = "inject " + kind.name.lower()
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for e in pair.dsp_events(after):
            if e["event"] == name:
                return e["t"]
        time.sleep(0.02)
    return None


def bus_trial(pair: Pair, cfg, trial: Trial) -> list[Row]:
    settle(pair, trial)
    n0 = len(pair.req("faults")["result"]["faults"])
    verb, *args = trial.action
    mark = time.monotonic()
    note = ""
    t_inj: float | None = mark
    if verb in ("inject", "force"):
        if verb == "inject":
            kind, magnitude, duration = args
            if kind == InjectKind.OVERPRESSURE and magnitude < 0:
                magnitude = 1.1 * cfg.rig.overpressure
            pair.inject(Inject(kind, magnitude, duration))
        else:
            kind = InjectKind.SINE if args[1] else InjectKind.STEP
            pair.inject(Inject(kind, args[0], 0.0, args[1]))
        t_inj = _inject_time(pair, kind, mark)
    elif verb in ("command", "gains"):
        name, cargs = (args[0], args[1]) if verb == "command" else ("gains", {"kind": args[0], "values": args[1]})
        reply = pair.req(name, cargs)
        if not reply.get("ok") and verb == "gains":
            first = reply.get("error", "")
            reply = pair.req(name, {**cargs, "force": True})
            note = f"forced past: {first}" if reply.get("ok") else ""
        if not reply.get("ok"):
            note = f"refused: {reply.get('error')}"
    elif verb == "attack":
        from benchmarks.fault_attacks import ATTACKS, TRIAL_ATTACKS
        result = {**ATTACKS, **TRIAL_ATTACKS}[args[0]](pair, pair.group, args[1])
        note = f"{result.get('sent')} frames"
    elif verb == "overruns":
        n, gap = args
        starts = []
        for _ in range(n):  # stop the loop process (SIGSTOP) for 3 ms, every gap
            starts.append(time.monotonic())
            os.kill(pair.run.pid, signal.SIGSTOP)
            time.sleep(0.003)
            os.kill(pair.run.pid, signal.SIGCONT)
            time.sleep(max(0.0, gap - 0.003))
        k = cfg.safety.overrun_max  # the (overrun_max + 1)th stall, as it really came
        late = starts[k] + 0.003 - mark + cfg.loop.period
        trial = dataclasses.replace(trial, codes={c: (lambda _c, v=late: (v, f"the (safety.overrun_max + 1)th "
                                                  "stall of 3 ms as sent (the harness's sleeps stretch the 4 ms "
                                                  "gaps), + 1 period")) for c in trial.codes})
    time.sleep(trial.run)
    if verb == "gains":  # put the configured gains back for the next trial
        pair.req("gains", {"kind": args[0], "values": {k: getattr(getattr(cfg.controller, args[0]), k)
                                                       for k in args[1]}})
    if trial.clear:
        pair.inject(Inject(InjectKind.CLEAR))
    if t_inj is None:
        return [Row(int(c), code_name(c), trial.name, "bus", None, "", note="the DSP logged no injection")
                for c in trial.codes]
    faults = pair.req("faults")["result"]["faults"][n0:]
    records = [SimpleNamespace(code=f["code"], level=FaultLevel(f["level"]), t=pair.t0 + f["t"]) for f in faults]
    events = pair.dsp_events(t_inj)
    written = next((e["t"] - t_inj for e in events if e["event"] == "safe request"), None)
    dsp_safe = next((e["t"] - t_inj for e in events if e["event"] in SAFE_STATES), None)
    return rows_for(cfg, trial, "bus", records, lambda r: r.t - t_inj, written, dsp_safe, note)


def fault_trials(work: Path, group: str, cfg_args: list[str], names, log) -> list[Row]:
    cfg = apply_bus_arguments(load(cfg_args[1] if cfg_args else None),
                              argparse.Namespace(interface="udp_multicast", channel=group, bitrate=None, serial=None))
    rows: list[Row] = []
    pair = Pair(work, group, cfg_args, ["--enable"], "faults")
    try:
        for trial in TRIALS:
            if names is not None and trial.name not in names:
                continue
            if not trial.bus:
                rows += [Row(int(c), code_name(c), trial.name, "bus", None, "",
                             note=f"in process only: {trial.why_not_bus}") for c in trial.codes]
                continue
            log(f"faults: bus: {trial.name}")
            try:
                rows += bus_trial(pair, cfg, trial)
            except (CommandError, OSError, KeyError) as exc:
                rows += [Row(int(c), code_name(c), trial.name, "bus", None, "",
                             note=f"trial failed: {exc}") for c in trial.codes]
    finally:
        pair.close()
    return rows


def worker(work: Path, group: str, opts: dict) -> dict:
    from benchmarks.fault_attacks import attacks

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    cfg_args = ["--config", opts["config"]] if opts.get("config") else []
    names = tuple(opts["names"]) if opts.get("names") else None
    rows = fault_trials(work, group, cfg_args, names, log)
    return {"faults": [r.as_dict() for r in rows],
            "attacks": attacks(work, group, cfg_args, quick=opts.get("quick", False), log=log)}


def over_bus(config: str | None, names, quick: bool, log) -> dict:
    """Run the worker in a fresh network namespace; its report ({'faults': [...], 'attacks': [...]})."""
    import tempfile

    from hal.bench.netns import NetNs

    with tempfile.TemporaryDirectory(prefix="psfaults-", dir="/tmp") as d, NetNs() as ns:
        opts = json.dumps({"config": config, "names": list(names) if names else None, "quick": quick})
        proc = ns.run([sys.executable, "-m", "benchmarks.faults_bus", d, ns.group, opts], cwd=REPO,
                      stdout=subprocess.PIPE, stderr=None, text=True, timeout=900)
        if proc.returncode != 0:
            raise RuntimeError(f"the bus worker failed (exit {proc.returncode})")
        return last_json(proc.stdout)


if __name__ == "__main__":
    report = worker(Path(sys.argv[1]), sys.argv[2], json.loads(sys.argv[3]))
    print(json.dumps(report), flush=True)
