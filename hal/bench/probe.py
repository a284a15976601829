"""A bench client: drive a rig (emulated or real DSP) for a while and report what it saw.

    python -m hal.bench.probe --config FILE [-i IFACE -c CHANNEL | --serial URL] \\
        --duration 5 --u 30000 [--silence 0.5] [--inject KIND:MAGNITUDE:DURATION]

It waits for the DSP's first sensor frame, configures and activates the Rig, then runs a
1 kHz read -> write loop: u = +U for the first half of ``duration`` (extend), -U for the
second half (retract). With ``--silence S`` it then stops commanding but keeps reading for
S seconds, to watch the DSP's watchdog. It prints one JSON object: frames received and
lost, the sensor rate (least-squares slope of sample number over receive time), the positions at the phase changes, when the watchdog was reported,
and the rig's, link's and DSP's counters.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from hal.drivers import open_link
from hal.messages import DspState, Inject, Status
from hal.rig import Rig
from hal.sim.dsp import parse_inject
from hal.sim.server import Pacer, set_realtime
from pneuservo.cli.busargs import add_bus_arguments, apply_bus_arguments
from pneuservo.config.loader import load
from pneuservo.errors import PneuservoError, RigError


def run(rig: Rig, duration: float, u: float, silence: float, inject: Inject | None) -> dict:
    clock = time.monotonic
    t_wait = clock()
    while rig.read().seq < 0:  # the DSP may still be starting
        if clock() - t_wait > 5.0:
            raise RigError("no sensor frame within 5 s")
        time.sleep(0.001)
    rig.configure()
    rig.activate()
    if inject is not None:
        rig.link.send(inject)
    pacer = Pacer(0.001, clock)
    s = rig.sample
    first_seq, t_first = s.seq, s.t
    x0 = s.x
    x_mid = x_end = s.x
    lost = frames = 0
    max_age = 0.0
    flags = Status.NONE
    n_cmd = int(duration / 0.001)
    n_total = n_cmd + int(silence / 0.001)
    t_last_cmd = watchdog_after = None
    ts, seqs = [s.t], [s.seq]
    for k in range(n_total):
        pacer.wait()
        s = rig.read()
        if s.fresh:
            ts.append(s.t)
            seqs.append(s.seq)
        frames += s.frames
        lost += s.lost
        flags |= s.status
        max_age = max(max_age, s.age)
        if k < n_cmd:
            rig.write(u if k < n_cmd // 2 else -u)
            t_last_cmd = clock()
            if k == n_cmd // 2 - 1:
                x_mid = s.x
            elif k == n_cmd - 1:
                x_end = s.x
        elif watchdog_after is None and s.status & Status.WATCHDOG:
            watchdog_after = s.t - t_last_cmd
    status = rig.dsp_status
    return {
        "duration": duration, "frames": frames + 1, "lost": lost, "seq_first": first_seq, "seq_last": s.seq,
        "rate": slope(ts, seqs), "rate_endpoints": (s.seq - first_seq) / (s.t - t_first) if s.t > t_first else 0.0,
        "x0": x0, "x_mid": x_mid, "x_end": x_end, "max_age": max_age, "flags": int(flags),
        "watchdog_after": watchdog_after,
        "dsp_state": DspState(status.state).name if status else None,
        "dsp_flags": int(status.flags) if status else None,
        "dsp_rx_bad": status.rx_bad if status else None,
        "dsp_watchdog_trips": status.watchdog_trips if status else None,
        "faults": [(int(f.code), f.value) for f in rig.faults],
        "rig": rig.stats, "link": rig.link.stats, "overruns": pacer.overruns,
    }


def slope(t: list[float], y: list[int]) -> float:
    """Least-squares dy/dt: the sensor rate [1/s], robust to the jitter of single receive times."""
    n = len(t)
    if n < 2:
        return 0.0
    tm, ym = sum(t) / n, sum(y) / n
    sxx = sum((a - tm) ** 2 for a in t)
    return sum((a - tm) * (b - ym) for a, b in zip(t, y)) / sxx if sxx > 0 else 0.0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m hal.bench.probe", description=__doc__.splitlines()[0])
    p.add_argument("--config", metavar="FILE")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY.PATH=VALUE")
    add_bus_arguments(p)
    p.add_argument("--duration", type=float, default=5.0, metavar="S")
    p.add_argument("--u", type=float, default=3e4, metavar="PA", help="command magnitude [Pa gauge]")
    p.add_argument("--silence", type=float, default=0.0, metavar="S", help="then stop commanding for S")
    p.add_argument("--inject", metavar="KIND:MAG:DUR", help="send one Inject to the DSP after activating")
    p.add_argument("--realtime", type=int, metavar="PRIO", help="run under SCHED_FIFO at this priority (1-99)")
    args = p.parse_args(argv)
    try:
        cfg = apply_bus_arguments(load(args.config, args.overrides), args)
        if args.realtime is not None:
            set_realtime(args.realtime)
        inject = parse_inject(args.inject) if args.inject else None
        with Rig(open_link(cfg.rig, role="pc"), cfg.rig) as rig:
            report = run(rig, args.duration, args.u, args.silence, inject)
    except (PneuservoError, ValueError, KeyError) as exc:
        print(f"probe: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(report), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
