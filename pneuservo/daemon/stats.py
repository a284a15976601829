"""Loop statistics kept all the time: fixed-bin histograms of cycle timing, and overruns.

Recording is O(1) and allocates nothing but the int it adds: a value in ns is divided into
its bin of a preallocated ``array('q')`` (1 us bins, so p99.9 is exact to 1 us), with one
underflow and one overflow bin and the exact min/max/sum kept beside. Percentiles are read
from the cumulative counts with numpy, in ``summary()``, which the loop calls at 10 Hz for
the status and every 10 s for the log event: never per cycle.

A percentile is reported as the upper edge of the bin that holds it (the highest value
the bin stands for, HdrHistogram's convention), capped at the exact maximum; values in the
under/overflow bins report the exact min/max.
"""

from __future__ import annotations

from array import array

import numpy as np

QUANTILES = (("p50", 0.5), ("p99", 0.99), ("p99.9", 0.999))


class Histogram:
    """Counts of integer values [ns] in bins of ``bin`` ns over [lo, hi), plus under/overflow."""

    __slots__ = ("lo", "hi", "bin", "nbins", "counts", "n", "total", "min", "max")

    def __init__(self, lo: int, hi: int, bin: int = 1000) -> None:
        if not (bin > 0 and hi > lo and (hi - lo) % bin == 0):
            raise ValueError(f"histogram [{lo}, {hi}) must be a whole number of {bin} ns bins")
        self.lo, self.hi, self.bin = lo, hi, bin
        self.nbins = (hi - lo) // bin
        self.counts = array("q", bytes(8 * (self.nbins + 2)))  # [underflow, bins..., overflow]
        self.reset()

    def reset(self) -> None:
        counts = self.counts
        for i in range(len(counts)):
            counts[i] = 0
        self.n = 0
        self.total = 0
        self.min = 0
        self.max = 0

    def record(self, v: int) -> None:
        if v < self.lo:
            i = 0
        elif v >= self.hi:
            i = self.nbins + 1
        else:
            i = (v - self.lo) // self.bin + 1
        self.counts[i] += 1
        if self.n == 0:
            self.min = self.max = v
        elif v > self.max:
            self.max = v
        elif v < self.min:
            self.min = v
        self.n += 1
        self.total += v

    def quantile(self, q: float) -> int:
        """The value [ns] at or below which a fraction q of the records lie (see module doc)."""
        if self.n == 0:
            return 0
        cum = np.cumsum(np.frombuffer(self.counts, dtype=np.int64))
        rank = max(1, int(np.ceil(q * self.n)))
        i = int(np.searchsorted(cum, rank))
        return self._edge(i)

    def _edge(self, i: int) -> int:
        if i == 0:
            return self.min
        if i > self.nbins:
            return self.max
        return min(self.lo + i * self.bin, self.max)

    def summary(self) -> dict[str, float]:
        """n, mean, min, p50, p99, p99.9, max; values in seconds."""
        out: dict[str, float] = {"n": self.n}
        if self.n == 0:
            out.update({"mean": 0.0, "min": 0.0, **{k: 0.0 for k, _ in QUANTILES}, "max": 0.0})
            return out
        cum = np.cumsum(np.frombuffer(self.counts, dtype=np.int64))
        ranks = np.maximum(1, np.ceil(np.array([q for _, q in QUANTILES]) * self.n)).astype(np.int64)
        idx = np.searchsorted(cum, ranks)
        out["mean"] = _s(self.total / self.n)
        out["min"] = _s(self.min)
        for (name, _), i in zip(QUANTILES, idx):
            out[name] = _s(self._edge(int(i)))
        out["max"] = _s(self.max)
        out["overflow"] = int(self.counts[self.nbins + 1])
        return out


def _s(ns: float) -> float:
    return round(ns * 1e-9, 9)  # whole ns: 1e-9 * 1000 is 1.0000000000000002e-06


PHASES = ("read", "control", "write", "telemetry", "commands", "housekeeping")  # housekeeping: status, notify, gc


class LoopStats:
    """The loop's histograms: wake latency, period jitter (actual - nominal period, signed),
    compute time per phase and per cycle; overruns and missed slots."""

    def __init__(self, period: float, span: float = 2e-3, bin: float = 1e-6) -> None:
        self.period = round(period * 1e9)
        b = round(bin * 1e9)
        hi = round(span * 1e9)
        self.wake_latency = Histogram(0, hi, b)
        self.jitter = Histogram(-hi, hi, b)
        self.phases = {name: Histogram(0, hi, b) for name in PHASES}
        self.read, self.control, self.write, self.telemetry, self.commands, self.housekeeping = (
            self.phases[name] for name in PHASES)
        self.cycle = Histogram(0, hi, b)  # wake to end of the cycle's work
        self.reset()

    def reset(self) -> None:
        self.wake_latency.reset()
        self.jitter.reset()
        for h in self.phases.values():
            h.reset()
        self.cycle.reset()
        self.overruns = 0
        self.missed = 0
        self.cycles = 0
        self.gc_runs = 0
        self.gc_time = 0  # ns in controlled collections
        self._last_wake = -1

    def record(self, wake: int, latency: int, t_read: int, t_control: int, t_write: int,
               t_telemetry: int, t_commands: int, t_housekeeping: int, overrun: bool,
               missed: int = 0) -> None:
        """One cycle, all in ns: the wake time and latency, each phase's compute time."""
        self.wake_latency.record(latency)
        if self._last_wake >= 0 and not overrun:  # an overrun's period is a skip, not jitter
            self.jitter.record(wake - self._last_wake - self.period)
        self._last_wake = wake
        self.read.record(t_read)
        self.control.record(t_control)
        self.write.record(t_write)
        self.telemetry.record(t_telemetry)
        self.commands.record(t_commands)
        self.housekeeping.record(t_housekeeping)
        self.cycle.record(t_read + t_control + t_write + t_telemetry + t_commands + t_housekeeping)
        self.cycles += 1
        if overrun:
            self.overruns += 1
        self.missed += missed

    def record_gc(self, ns: int) -> None:
        self.gc_runs += 1
        self.gc_time += ns

    def summary(self) -> dict:
        """Everything, in seconds: {'cycles', 'overruns', 'missed', 'overrun_rate', 'wake_latency':
        {...}, 'jitter': {...}, 'phases': {name: {...}}, 'cycle': {...}, 'gc': {...}}."""
        return {
            "cycles": self.cycles,
            "overruns": self.overruns,
            "missed": self.missed,
            "overrun_rate": self.overruns / self.cycles if self.cycles else 0.0,
            "wake_latency": self.wake_latency.summary(),
            "jitter": self.jitter.summary(),
            "phases": {name: h.summary() for name, h in self.phases.items()},
            "cycle": self.cycle.summary(),
            "gc": {"runs": self.gc_runs, "time": _s(self.gc_time)},
        }

    def brief(self) -> dict[str, float]:
        """The few figures for the 10 Hz status block, flat."""
        lat = self.wake_latency.summary()
        cyc = self.cycle.summary()
        return {"cycles": self.cycles, "overruns": self.overruns, "missed": self.missed,
                "wake_p50": lat["p50"], "wake_p99": lat["p99"], "wake_p999": lat["p99.9"],
                "wake_max": lat["max"], "cycle_p99": cyc["p99"], "cycle_max": cyc["max"]}
