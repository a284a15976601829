"""Reference trajectories: x_d(t) and the derivatives the control laws need.

Every kind gives x, v = x', a = x'' and j = x''' (a ``Reference``) at time t [s], SI units,
starting from 0: references are relative to the piston's start. Disturbance forces use the
same kinds and the same parser, x being the force [N] (e.g. the paper's Fw = 5 + 5 sin(5 pi t)
is ``sine:amplitude=5,frequency=2.5,offset=5``).

A spec string is ``KIND:key=value,...``; omitted keys take their defaults:

    step:height,time                 x = height for t >= time
    ramp:slope,time                  x = slope (t - time) for t >= time
    sine:amplitude,frequency,offset  x = offset + amplitude sin(2 pi frequency t)
    chirp:amplitude,f0,f1,duration   linear chirp from f0 to f1 [Hz], 0 after duration
    move:distance,vmax,amax,jmax     jerk-limited point-to-point move (7-segment S-curve)
    profile:file                     CSV of t,x, clamped cubic spline (x made relative)
    impulse:magnitude,time,width     x = magnitude for time <= t < time + width
    const:value                      x = value
    SPEC + SPEC                      the sum (the ' + ' with spaces), e.g. a move with a sine on it

Each kind is a dataclass whose fields carry their bounds (config.typed.spec), so the
parser reuses the config builder's checks: unknown keys with a close-match suggestion,
finiteness, ranges, and each kind's own constraints. ``sample_into`` allocates nothing and
uses plain floats: it is cheap enough for the 1 ms loop.
"""

from __future__ import annotations

import bisect
import csv
import dataclasses
import difflib
import io
import math
from abc import ABC, abstractmethod
from array import array
from dataclasses import dataclass
from typing import ClassVar, get_type_hints

from pneuservo.config.typed import BuildError, Invalid, build, spec
from pneuservo.control.base import Reference
from pneuservo.errors import CommandError
from pneuservo.files import FileRefused, read_regular

TWO_PI = 2.0 * math.pi
MAX_DURATION = 1e6  # s: a longer move is a typo in its limits


class Trajectory(ABC):
    """One reference (or disturbance) signal of time."""

    kind: ClassVar[str]

    @abstractmethod
    def sample_into(self, t: float, ref: Reference) -> Reference:
        """Fill ``ref`` with x, v, a, j at time t [s] and return it."""

    def sample(self, t: float) -> Reference:
        return self.sample_into(t, Reference())

    def to_spec(self) -> str:
        """The spec string that parses back to this trajectory."""
        values = ((f.name, getattr(self, f.name)) for f in dataclasses.fields(self))  # type: ignore[arg-type]
        # repr() of a float parses back to the same float; a path is written as is.
        items = ",".join(f"{k}={v!r}" if isinstance(v, float) else f"{k}={v}" for k, v in values)
        return f"{self.kind}:{items}"


KINDS: dict[str, type[Trajectory]] = {}


def register(kind: str):
    def deco(cls: type[Trajectory]) -> type[Trajectory]:
        cls.kind = kind
        KINDS[kind] = cls
        return cls
    return deco


def fill(ref: Reference, x: float, v: float = 0.0, a: float = 0.0, j: float = 0.0) -> Reference:
    ref.x, ref.v, ref.a, ref.j = x, v, a, j
    return ref


@register("step")
@dataclass
class Step(Trajectory):
    height: float = spec(0.01, unit="m")
    time: float = spec(0.0, ge=0, unit="s")

    def sample_into(self, t: float, ref: Reference) -> Reference:
        return fill(ref, self.height if t >= self.time else 0.0)


@register("ramp")
@dataclass
class Ramp(Trajectory):
    slope: float = spec(0.1, unit="m/s")
    time: float = spec(0.0, ge=0, unit="s", doc="start of the ramp")

    def sample_into(self, t: float, ref: Reference) -> Reference:
        if t < self.time:
            return fill(ref, 0.0)
        return fill(ref, self.slope * (t - self.time), self.slope)


@register("sine")
@dataclass
class Sine(Trajectory):
    amplitude: float = spec(0.1, unit="m")
    frequency: float = spec(1.0, gt=0, unit="Hz")
    offset: float = spec(0.0, unit="m", doc="constant added to the sine")

    def sample_into(self, t: float, ref: Reference) -> Reference:
        w = TWO_PI * self.frequency
        s, c = math.sin(w * t), math.cos(w * t)
        A = self.amplitude
        return fill(ref, self.offset + A * s, A * w * c, -A * w * w * s, -A * w * w * w * c)


@register("chirp")
@dataclass
class Chirp(Trajectory):
    """x = amplitude sin(phi), phi = 2 pi (f0 t + (f1 - f0) t^2 / (2 duration)), 0 outside [0, duration]."""

    amplitude: float = spec(0.05, unit="m")
    f0: float = spec(0.5, ge=0, unit="Hz")
    f1: float = spec(5.0, ge=0, unit="Hz")
    duration: float = spec(5.0, gt=0, unit="s")

    def sample_into(self, t: float, ref: Reference) -> Reference:
        if t < 0.0 or t > self.duration:
            return fill(ref, 0.0)
        k = (self.f1 - self.f0) / self.duration
        phi = TWO_PI * (self.f0 * t + 0.5 * k * t * t)
        w = TWO_PI * (self.f0 + k * t)  # phi'
        w1 = TWO_PI * k  # phi'' (phi''' = 0)
        s, c = math.sin(phi), math.cos(phi)
        A = self.amplitude
        return fill(ref, A * s, A * w * c, A * (w1 * c - w * w * s),
                     -A * (w * w * w * c + 3.0 * w * w1 * s))


@register("move")
@dataclass
class Move(Trajectory):
    """Rest-to-rest move over ``distance`` with |v| <= vmax, |a| <= amax, |j| <= jmax.

    Seven segments of constant jerk (+J, 0, -J, 0, -J, 0, +J). A short move reaches neither
    vmax (no cruise) nor, shorter still, amax (no constant-acceleration segments); the peak
    velocity then solves distance = v_p T_a(v_p). The profile is time-symmetric.
    """

    distance: float = spec(0.1, unit="m")
    vmax: float = spec(0.5, gt=0, unit="m/s")
    amax: float = spec(5.0, gt=0, unit="m/s^2")
    jmax: float = spec(100.0, gt=0, unit="m/s^3")

    def __post_init__(self) -> None:
        D, V, A, J = abs(self.distance), self.vmax, self.amax, self.jmax
        if V * J >= A * A:  # vmax is reached only after a constant-acceleration segment
            Tj, Ta = A / J, V / A + A / J
        else:
            Tj = math.sqrt(V / J)
            Ta = 2.0 * Tj
        vp = V
        if V * Ta > D:  # vmax not reached: no cruise
            q = A * A / J  # the velocity gained in a pure jerk-up, jerk-down pair at amax
            vp = 0.5 * (-q + math.sqrt(q * q + 4.0 * D * A))
            if vp >= q:
                Tj, Ta = A / J, vp / A + A / J
            else:  # amax not reached either
                Tj = (D / (2.0 * J)) ** (1.0 / 3.0)
                Ta = 2.0 * Tj
                vp = J * Tj * Tj
        Tc = max(Ta - 2.0 * Tj, 0.0)
        Tv = (D - vp * Ta) / vp if vp > 0 and D > vp * Ta else 0.0
        if not 2.0 * Ta + Tv <= MAX_DURATION:
            raise Invalid("distance", f"the move would last {2.0 * Ta + Tv:.3g} s (over {MAX_DURATION:g} s)")
        sj = math.copysign(J, self.distance)
        self.peak_velocity = math.copysign(vp, self.distance)
        durations = (Tj, Tc, Tj, Tv, Tj, Tc, Tj)
        self._jerk = (sj, 0.0, -sj, 0.0, -sj, 0.0, sj)
        self._t: list[float] = []
        self._x: list[float] = []
        self._v: list[float] = []
        self._a: list[float] = []
        t = x = v = a = 0.0
        for T, j in zip(durations, self._jerk):
            self._t.append(t)
            self._x.append(x)
            self._v.append(v)
            self._a.append(a)
            x += v * T + a * T * T / 2.0 + j * T * T * T / 6.0
            v += a * T + j * T * T / 2.0
            a += j * T
            t += T
        self.duration = t

    def sample_into(self, t: float, ref: Reference) -> Reference:
        if t <= 0.0:
            return fill(ref, 0.0)
        if t >= self.duration:
            return fill(ref, self.distance)
        i = bisect.bisect_right(self._t, t) - 1
        s = t - self._t[i]
        j, a, v = self._jerk[i], self._a[i], self._v[i]
        return fill(ref, self._x[i] + s * (v + s * (a / 2.0 + s * j / 6.0)),
                     v + s * (a + s * j / 2.0), a + s * j, j)


MAX_PROFILE = 4 << 20  # bytes: a profile file beyond this is refused (~100k rows of t,x)
# Rows: the profile reaches the loop as 5 doubles a row (ipc's pickle of two arrays), and the
# loop unpickles it within a cycle's commands phase (100k rows: 4 MB, about 1 ms here).
MAX_PROFILE_ROWS = 100_000


def _read_profile(path: str) -> tuple[list[float], list[float]]:
    """t, x columns of a CSV file; an optional header line and '#' comments are skipped.
    Errors name the line, never its content: the daemon reads the file with its own
    rights, and a refusal goes back to the client."""
    ts: list[float] = []
    xs: list[float] = []
    try:
        text = read_regular(path, MAX_PROFILE)
    except FileRefused as exc:
        raise Invalid("file", f"cannot read {path!r}: {exc}") from None
    try:
        for lineno, row in enumerate(csv.reader(io.StringIO(text, newline="")), 1):
            if not row or not "".join(row).strip() or row[0].lstrip().startswith("#"):
                continue
            if len(row) != 2:
                raise Invalid("file", f"{path}:{lineno}: expected 2 columns t,x, got {len(row)}")
            try:
                t, x = float(row[0]), float(row[1])
            except ValueError:
                if not ts and [c.strip().lower() for c in row] == ["t", "x"]:
                    continue
                raise Invalid("file", f"{path}:{lineno}: not a number in t,x") from None
            if not (math.isfinite(t) and math.isfinite(x)):
                raise Invalid("file", f"{path}:{lineno}: values must be finite")
            if ts and t <= ts[-1]:
                raise Invalid("file", f"{path}:{lineno}: t must increase strictly, got {t} after {ts[-1]}")
            ts.append(t)
            xs.append(x)
    except csv.Error as exc:
        raise Invalid("file", f"cannot read {path!r}: {exc}") from None
    if len(ts) < 2:
        raise Invalid("file", f"{path}: needs at least 2 rows of t,x, got {len(ts)}")
    if len(ts) > MAX_PROFILE_ROWS:
        raise Invalid("file", f"{path}: {len(ts)} rows of t,x, more than the {MAX_PROFILE_ROWS} taken")
    return ts, xs


def clamped_spline(ts: list[float], xs: list[float]) -> list[tuple[float, float, float, float]]:
    """Per-interval cubic coefficients (x, x', x''/2, x'''/6 at the interval start), zero end slopes."""
    n = len(ts)
    h = [ts[i + 1] - ts[i] for i in range(n - 1)]
    d = [(xs[i + 1] - xs[i]) / h[i] for i in range(n - 1)]
    # Tridiagonal system for the second derivatives M (x'(t0) = x'(tn) = 0), Thomas algorithm.
    sub = [0.0] + h
    diag = [2 * h[0]] + [2 * (h[i - 1] + h[i]) for i in range(1, n - 1)] + [2 * h[-1]]
    sup = h + [0.0]
    rhs = [6 * d[0]] + [6 * (d[i] - d[i - 1]) for i in range(1, n - 1)] + [-6 * d[-1]]
    for i in range(1, n):
        w = sub[i] / diag[i - 1]
        diag[i] -= w * sup[i - 1]
        rhs[i] -= w * rhs[i - 1]
    M = [0.0] * n
    M[-1] = rhs[-1] / diag[-1]
    for i in range(n - 2, -1, -1):
        M[i] = (rhs[i] - sup[i] * M[i + 1]) / diag[i]
    return [(xs[i], d[i] - h[i] * (2 * M[i] + M[i + 1]) / 6, M[i] / 2, (M[i + 1] - M[i]) / (6 * h[i]))
            for i in range(n - 1)]


@register("profile")
@dataclass
class Profile(Trajectory):
    """A recorded or designed path: CSV rows t [s], x [m], at least two, t strictly increasing.

    x is taken relative to its first row (references start from 0). A clamped cubic spline
    (zero slope at both ends) gives continuous x, v, a and a piecewise-constant j; before
    the first and after the last row the reference holds still.
    """

    file: str = spec(doc="path of the CSV file")

    def __post_init__(self) -> None:
        ts, xs = _read_profile(self.file)
        self.fit(ts, [x - xs[0] for x in xs])

    def fit(self, ts: list[float], xs: list[float]) -> None:
        """The spline through the rows (t [s], x [m]), in flat arrays of doubles, not lists of
        tuples: the loop unpickles them as one copy (60k rows: 0.3 ms, against 35 ms for the
        lists, 35 cycles without control)."""
        self._t = array("d", ts)
        self._end = xs[-1]
        self._c = array("d", [c for row in clamped_spline(ts, xs) for c in row])

    def sample_into(self, t: float, ref: Reference) -> Reference:
        ts = self._t
        if t <= ts[0]:
            return fill(ref, 0.0)
        if t >= ts[-1]:
            return fill(ref, self._end)
        i = bisect.bisect_right(ts, t) - 1
        s = t - ts[i]
        c = self._c
        k = 4 * i
        c0, c1, c2, c3 = c[k], c[k + 1], c[k + 2], c[k + 3]
        return fill(ref, c0 + s * (c1 + s * (c2 + s * c3)), c1 + s * (2 * c2 + 3 * s * c3),
                     2 * c2 + 6 * s * c3, 6 * c3)


@register("impulse")
@dataclass
class Impulse(Trajectory):
    """A rectangular pulse, e.g. a force knock on the piston in steady state (Fig. 11)."""

    magnitude: float = spec(10.0, unit="N")
    time: float = spec(0.5, ge=0, unit="s")
    width: float = spec(0.01, gt=0, unit="s")

    def sample_into(self, t: float, ref: Reference) -> Reference:
        return fill(ref, self.magnitude if self.time <= t < self.time + self.width else 0.0)


@register("const")
@dataclass
class Const(Trajectory):
    value: float = spec(0.0)

    def sample_into(self, t: float, ref: Reference) -> Reference:
        return fill(ref, self.value)


class Sum(Trajectory):
    """The sum of several trajectories (``SPEC + SPEC``): x, v, a and j add."""

    kind = "sum"

    def __init__(self, parts: list[Trajectory]) -> None:
        self.parts = parts
        self._scratch = Reference()

    def sample_into(self, t: float, ref: Reference) -> Reference:
        x = v = a = j = 0.0
        r = self._scratch
        for p in self.parts:
            p.sample_into(t, r)
            x, v, a, j = x + r.x, v + r.v, a + r.a, j + r.j
        return fill(ref, x, v, a, j)

    def to_spec(self) -> str:
        return " + ".join(p.to_spec() for p in self.parts)


def parse(text: str) -> Trajectory:
    """Build a trajectory from ``KIND:key=value,...`` (or a sum ``SPEC + SPEC``), or raise
    CommandError in one line."""
    if not isinstance(text, str):
        raise CommandError(f"trajectory spec must be a string, got {type(text).__name__}")
    if " + " in text:
        return Sum([parse(part.strip()) for part in text.split(" + ")])

    def fail(key: str, reason: str) -> CommandError:
        return CommandError(f"trajectory {text!r}: {key}: {reason}" if key else f"trajectory {text!r}: {reason}")

    head, _, rest = text.partition(":")
    kind = head.strip().lower()
    cls = KINDS.get(kind)
    if cls is None:
        hint = difflib.get_close_matches(kind, list(KINDS), n=1)
        extra = f" (did you mean {hint[0]!r}?)" if hint else f" (known: {', '.join(KINDS)})"
        raise fail("", f"unknown kind {kind!r}{extra}")
    hints = get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    data: dict[str, object] = {}
    for item in rest.split(","):
        if not item.strip():
            continue
        key, eq, raw = item.partition("=")
        key, raw = key.strip(), raw.strip()
        if not eq:
            raise fail(key, "expected key=value")
        if key in data:
            raise fail(key, "given twice")
        if key in names and hints[key] is float:
            try:
                data[key] = float(raw)
            except ValueError:
                raise fail(key, f"must be a number, got {raw!r}") from None
        else:
            data[key] = raw
    try:
        return build(cls, data)
    except BuildError as exc:
        raise CommandError(f"trajectory {text!r}: {exc}") from None
