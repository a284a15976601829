"""Loop statistics kept all the time: fixed-bin histograms of cycle timing, and overruns.

Recording is O(1) and allocates nothing but the int it adds: a value in ns is divided into
its bin of a preallocated int64 buffer (1 us bins, so p99.9 is exact to 1 us), with one
underflow and one overflow bin and the exact n/sum/min/max kept beside. Percentiles are read
from the cumulative counts with numpy, in ``summary()``: never per cycle.

The whole of a LoopStats lives in one int64 buffer, which may be a shared-memory segment
(``LoopStats.create(period, shared=True)``): the service process attaches to it read-only
(``LoopStats.attach(name)``) and computes the status's and the log's percentiles itself,
so the loop never does. A reader may see a cycle half-recorded; the quantiles' ranks come
from the counts themselves, so a torn read is off by that one cycle at most.

A percentile is reported as the upper edge of the bin that holds it (the highest value
the bin stands for, HdrHistogram's convention), capped at the exact maximum; values in the
under/overflow bins report the exact min/max.
"""

from __future__ import annotations

import mmap
import os
from multiprocessing import shared_memory
from pathlib import Path

import numpy as np

QUANTILES = (("p50", 0.5), ("p99", 0.99), ("p99.9", 0.999))
_N, _TOTAL, _MIN, _MAX = range(4)  # a histogram's slots before its counts
_HEAD = 4


class Histogram:
    """Counts of integer values [ns] in bins of ``bin`` ns over [lo, hi), plus under/overflow.
    ``buf``: an int64 memoryview of ``Histogram.slots(lo, hi, bin)`` items to live in."""

    __slots__ = ("lo", "hi", "bin", "nbins", "_over", "_b", "counts")

    @staticmethod
    def slots(lo: int, hi: int, bin: int) -> int:
        return _HEAD + (hi - lo) // bin + 2

    def __init__(self, lo: int, hi: int, bin: int = 1000, buf: memoryview | None = None) -> None:
        if not (bin > 0 and hi > lo and (hi - lo) % bin == 0):
            raise ValueError(f"histogram [{lo}, {hi}) must be a whole number of {bin} ns bins")
        self.lo, self.hi, self.bin = lo, hi, bin
        self.nbins = (hi - lo) // bin
        self._over = _HEAD + self.nbins + 1
        if buf is None:
            buf = memoryview(bytearray(8 * self.slots(lo, hi, bin))).cast("q")
        self._b = buf
        self.counts = buf[_HEAD:]  # [underflow, bins..., overflow]

    n = property(lambda self: self._b[_N])
    total = property(lambda self: self._b[_TOTAL])
    min = property(lambda self: self._b[_MIN])
    max = property(lambda self: self._b[_MAX])

    def reset(self) -> None:
        b = self._b
        for i in range(len(b)):
            b[i] = 0

    def record(self, v: int) -> None:
        # Per cycle, a dozen times: literal slots (_N, _TOTAL, _MIN, _MAX = 0..3) and locals,
        # which CPython runs about a third faster than the named constants.
        b = self._b
        lo = self.lo
        if v < lo:
            i = 4
        elif v >= self.hi:
            i = self._over
        else:
            i = 5 + (v - lo) // self.bin
        b[i] += 1
        n = b[0]
        if n == 0:
            b[2] = b[3] = v
        elif v > b[3]:
            b[3] = v
        elif v < b[2]:
            b[2] = v
        b[0] = n + 1
        b[1] += v

    def _cum(self) -> np.ndarray:
        return np.cumsum(np.frombuffer(self.counts, dtype=np.int64))

    def quantile(self, q: float) -> int:
        """The value [ns] at or below which a fraction q of the records lie (see module doc)."""
        cum = self._cum()
        n = int(cum[-1])
        if n == 0:
            return 0
        rank = max(1, int(np.ceil(q * n)))
        return self._edge(int(np.searchsorted(cum, rank)))

    def _edge(self, i: int) -> int:
        if i == 0:
            return self.min
        if i > self.nbins:
            return self.max
        return min(self.lo + i * self.bin, self.max)

    def summary(self) -> dict[str, float]:
        """n, mean, min, p50, p99, p99.9, max, overflow; values in seconds."""
        cum = self._cum()
        n = int(cum[-1])
        out: dict[str, float] = {"n": n}
        if n == 0:
            out.update({"mean": 0.0, "min": 0.0, **{k: 0.0 for k, _ in QUANTILES}, "max": 0.0, "overflow": 0})
            return out
        ranks = np.maximum(1, np.ceil(np.array([q for _, q in QUANTILES]) * n)).astype(np.int64)
        idx = np.searchsorted(cum, ranks)
        out["mean"] = _s(self.total / max(1, self.n))
        out["min"] = _s(self.min)
        for (name, _), i in zip(QUANTILES, idx):
            out[name] = _s(self._edge(int(i)))
        out["max"] = _s(self.max)
        out["overflow"] = int(self.counts[self.nbins + 1])
        return out

    def counts_us(self) -> dict[int, int]:
        """The non-empty bins as {upper edge [us]: count} (under/overflow at the exact min/max),
        for a histogram plot; values beyond the range are reported at their exact extremes."""
        c = np.frombuffer(self.counts, dtype=np.int64)
        out = {}
        for i in np.flatnonzero(c):
            out[round(self._edge(int(i)) / 1000)] = out.get(round(self._edge(int(i)) / 1000), 0) + int(c[i])
        return out


def _s(ns: float) -> float:
    return round(ns * 1e-9, 9)  # whole ns: 1e-9 * 1000 is 1.0000000000000002e-06


PHASES = ("read", "control", "write", "telemetry", "commands", "housekeeping")  # housekeeping: status, notify, gc
# The latencies, all against the cycle's deadline except sleep (against the sleep's own target,
# deadline - spin, as cyclictest measures it): sleep return, wake (after the spin), command written.
LATENCIES = ("sleep_latency", "wake_latency", "write_latency")
_SCALARS = ("cycles", "overruns", "missed", "gc_runs", "gc_time", "no_sleep")
_MAGIC = 0x504E535653544131  # 'PNSVSTA1': a LoopStats buffer of this layout
_HEADER = ("magic", "period", "span", "bin") + _SCALARS
_SLOT = {name: i for i, name in enumerate(_HEADER)}
_CYCLES, _OVERRUNS, _MISSED, _NO_SLEEP = (_SLOT[k] for k in ("cycles", "overruns", "missed", "no_sleep"))


class LoopStats:
    """The loop's histograms: sleep, wake and write latency, period jitter (actual - nominal
    period, signed), compute time per phase and per cycle; overruns and missed slots."""

    def __init__(self, period: float, span: float = 2e-3, bin: float = 1e-6, *,
                 buf: memoryview | None = None, shm: shared_memory.SharedMemory | None = None,
                 name: str = "") -> None:
        self.period = round(period * 1e9)
        b = round(bin * 1e9)
        hi = round(span * 1e9)
        size = self.size(self.period, hi, b)
        if buf is None:
            buf = memoryview(bytearray(8 * size)).cast("q")
        self._shm, self.name, self._v = shm, name, buf
        at = len(_HEADER)
        hists = {}
        for key, lo in [(k, 0) for k in LATENCIES] + [("jitter", -hi)] + [(k, 0) for k in PHASES] + [("cycle", 0)]:
            n = Histogram.slots(lo, hi, b)
            hists[key] = Histogram(lo, hi, b, buf[at:at + n])
            at += n
        self.sleep_latency, self.wake_latency, self.write_latency = (hists[k] for k in LATENCIES)
        self.jitter = hists["jitter"]
        self.phases = {name: hists[name] for name in PHASES}
        self.read, self.control, self.write, self.telemetry, self.commands, self.housekeeping = (
            self.phases[name] for name in PHASES)
        self._hists = tuple(hists.values())
        self.cycle = hists["cycle"]  # the sum of the phases and the record: wake to end of the cycle's work
        self._last_wake = -1
        if buf[_SLOT["magic"]] != _MAGIC:  # a fresh buffer (an attached one is read as it is)
            self.reset()
            buf[_SLOT["period"]], buf[_SLOT["span"]], buf[_SLOT["bin"]] = self.period, hi, b
            buf[_SLOT["magic"]] = _MAGIC

    @staticmethod
    def size(period: int, hi: int, b: int) -> int:
        """int64 items of the buffer: the header and every histogram."""
        n_hist = len(LATENCIES) + len(PHASES) + 1
        return len(_HEADER) + n_hist * Histogram.slots(0, hi, b) + Histogram.slots(-hi, hi, b)

    @classmethod
    def create(cls, period: float, span: float = 2e-3, bin: float = 1e-6, shared: bool = False) -> "LoopStats":
        """New stats; ``shared``: in a shared-memory segment the service can attach to by
        ``.name`` (the creator unlinks it with ``close()``)."""
        if not shared:
            return cls(period, span, bin)
        size = 8 * cls.size(round(period * 1e9), round(span * 1e9), round(bin * 1e9))
        shm = shared_memory.SharedMemory(create=True, size=size)
        os.chmod(Path("/dev/shm") / shm.name.lstrip("/"), 0o640)  # readable as the telemetry ring is
        buf = shm.buf.cast("q")
        buf[_SLOT["magic"]] = 0
        return cls(period, span, bin, buf=buf, shm=shm, name=shm.name.lstrip("/"))

    @classmethod
    def attach(cls, name: str) -> "LoopStats":
        """A read-only view of another process's shared stats (mapped from /dev/shm directly,
        as telemetry.Ring.attach does, so the resource tracker never unlinks it)."""
        path = Path("/dev/shm") / name.lstrip("/")
        fd = os.open(path, os.O_RDONLY)
        try:
            m = mmap.mmap(fd, 0, prot=mmap.PROT_READ)
        finally:
            os.close(fd)
        buf = memoryview(m).cast("q")
        if buf[_SLOT["magic"]] != _MAGIC:
            raise ValueError(f"{path} is not the loop's statistics of this version")
        period, hi, b = buf[_SLOT["period"]], buf[_SLOT["span"]], buf[_SLOT["bin"]]
        if len(buf) < cls.size(period, hi, b):
            raise ValueError(f"{path} is too short for the loop's statistics")
        return cls(period * 1e-9, hi * 1e-9, b * 1e-9, buf=buf, name=name)

    def close(self) -> None:
        """The creator's: release and unlink the shared segment (a no-op otherwise)."""
        shm, self._shm = self._shm, None
        if shm is None:
            return
        views = [h.counts for h in self._hists] + [h._b for h in self._hists] + [self._v]
        copy = LoopStats(self.period * 1e-9, self.cycle.hi * 1e-9, self.cycle.bin * 1e-9,
                         buf=memoryview(bytearray(self._v.tobytes())).cast("q"))
        self.__dict__.update({k: v for k, v in copy.__dict__.items() if k not in ("_shm", "name", "_last_wake")})
        for view in views:  # the segment closes only once nothing views it
            view.release()
        shm.close()
        shm.unlink()

    cycles = property(lambda self: self._v[_SLOT["cycles"]])
    overruns = property(lambda self: self._v[_SLOT["overruns"]])
    missed = property(lambda self: self._v[_SLOT["missed"]])
    gc_runs = property(lambda self: self._v[_SLOT["gc_runs"]])
    gc_time = property(lambda self: self._v[_SLOT["gc_time"]])  # ns in controlled collections
    no_sleep = property(lambda self: self._v[_SLOT["no_sleep"]])  # cycles that had no time to sleep

    def reset(self) -> None:
        v = self._v
        for i in range(len(_HEADER), len(v)):
            v[i] = 0
        for name in _SCALARS:
            v[_SLOT[name]] = 0
        self._last_wake = -1

    def record(self, wake: int, latency: int, t_read: int, t_control: int, t_write: int,
               t_telemetry: int, t_commands: int, t_housekeeping: int, overrun: bool,
               missed: int = 0, sleep_latency: int = -1, t_stats: int = 0) -> None:
        """One cycle, all in ns: the wake time and latency, each phase's compute time, the
        sleep's return latency (-1: the cycle had no time left to sleep) and the time the
        last call of record() took (in the cycle's total: a record cannot time itself)."""
        self.wake_latency.record(latency)
        self.write_latency.record(latency + t_read + t_control + t_write)
        v = self._v
        if sleep_latency >= 0:
            self.sleep_latency.record(sleep_latency)
        else:
            v[_NO_SLEEP] += 1
        if self._last_wake >= 0 and not overrun:  # an overrun's period is a skip, not jitter
            self.jitter.record(wake - self._last_wake - self.period)
        self._last_wake = wake
        self.read.record(t_read)
        self.control.record(t_control)
        self.write.record(t_write)
        self.telemetry.record(t_telemetry)
        self.commands.record(t_commands)
        self.housekeeping.record(t_housekeeping)
        self.cycle.record(t_read + t_control + t_write + t_telemetry + t_commands + t_housekeeping + t_stats)
        v[_CYCLES] += 1
        if overrun:
            v[_OVERRUNS] += 1
        v[_MISSED] += missed

    def record_gc(self, ns: int) -> None:
        v = self._v
        v[_SLOT["gc_runs"]] += 1
        v[_SLOT["gc_time"]] += ns

    def summary(self) -> dict:
        """Everything, in seconds: {'cycles', 'overruns', 'missed', 'overrun_rate',
        'sleep_latency'/'wake_latency'/'write_latency'/'jitter': {...}, 'phases': {name: {...}},
        'cycle': {...}, 'gc': {...}, 'no_sleep'}."""
        cycles = self.cycles
        return {
            "cycles": cycles,
            "overruns": self.overruns,
            "missed": self.missed,
            "overrun_rate": self.overruns / cycles if cycles else 0.0,
            **{name: getattr(self, name).summary() for name in LATENCIES},
            "no_sleep": self.no_sleep,
            "jitter": self.jitter.summary(),
            "phases": {name: h.summary() for name, h in self.phases.items()},
            "cycle": self.cycle.summary(),
            "gc": {"runs": self.gc_runs, "time": _s(self.gc_time)},
        }

    def brief(self) -> dict[str, float]:
        """The few figures for the status block, flat."""
        lat = self.wake_latency.summary()
        sleep = self.sleep_latency.summary()
        write = self.write_latency.summary()
        cyc = self.cycle.summary()
        return {"cycles": self.cycles, "overruns": self.overruns, "missed": self.missed,
                "wake_p50": lat["p50"], "wake_p99": lat["p99"], "wake_p999": lat["p99.9"],
                "wake_max": lat["max"], "sleep_p99": sleep["p99"], "sleep_max": sleep["max"],
                "write_p99": write["p99"], "write_max": write["max"],
                "cycle_p99": cyc["p99"], "cycle_max": cyc["max"]}

