"""Trajectories: derivatives against finite differences, the S-curve's limits, the parser."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from pneuservo.control.base import Reference
from pneuservo.errors import CommandError
from pneuservo.trajectory import KINDS, Chirp, Move, Profile, Ramp, Sine, Step, clamped_spline, parse

H = 1e-6


def assert_derivatives(traj, t: float, scale: tuple[float, float, float]) -> None:
    """v, a, j against central differences of x, v, a at t; ``scale`` sizes the tolerance."""
    lo, mid, hi = traj.sample(t - H), traj.sample(t), traj.sample(t + H)
    for name, deriv, (f_lo, f_hi), s in (("v", mid.v, (lo.x, hi.x), scale[0]),
                                        ("a", mid.a, (lo.v, hi.v), scale[1]),
                                        ("j", mid.j, (lo.a, hi.a), scale[2])):
        fd = (f_hi - f_lo) / (2 * H)
        assert fd == pytest.approx(deriv, rel=1e-4, abs=1e-5 * s + 1e-8), (name, t, fd, deriv)


@given(A=st.floats(-0.2, 0.2), f=st.floats(0.1, 10.0), off=st.floats(-0.1, 0.1), t=st.floats(0.0, 3.0))
def test_sine_derivatives(A: float, f: float, off: float, t: float) -> None:
    w = 2 * math.pi * f
    traj = Sine(A, f, off)
    assert_derivatives(traj, t, (abs(A) * w, abs(A) * w**2, abs(A) * w**3))
    assert traj.sample(0.0).x == pytest.approx(off)


@given(A=st.floats(0.01, 0.2), f0=st.floats(0.0, 5.0), f1=st.floats(0.0, 10.0), T=st.floats(0.5, 5.0),
       frac=st.floats(0.001, 0.999))
def test_chirp_derivatives(A: float, f0: float, f1: float, T: float, frac: float) -> None:
    traj = Chirp(A, f0, f1, T)
    w = 2 * math.pi * max(f0, f1, 0.1)
    assert_derivatives(traj, frac * T, (A * w, A * w**2, A * w**3))
    # Instantaneous frequency is f0 at the start, f1 at the end: phase slope of the sine.
    assert traj.sample(0.0).v == pytest.approx(A * 2 * math.pi * f0, abs=1e-12)
    after = traj.sample(T + 0.01)
    assert (after.x, after.v, after.a, after.j) == (0.0, 0.0, 0.0, 0.0)


@given(slope=st.floats(-1, 1), t0=st.floats(0, 1), t=st.floats(0, 2))
def test_ramp_and_step(slope: float, t0: float, t: float) -> None:
    r = Ramp(slope, t0).sample(t)
    assert r.x == pytest.approx(slope * (t - t0) if t >= t0 else 0.0)
    assert r.v == (slope if t >= t0 else 0.0)
    s = Step(0.05, t0).sample(t)
    assert s.x == (0.05 if t >= t0 else 0.0) and s.v == 0.0


moves = st.builds(Move, distance=st.floats(-0.3, 0.3).filter(lambda d: abs(d) > 1e-5),
                  vmax=st.floats(0.01, 2.0), amax=st.floats(0.1, 50.0), jmax=st.floats(1.0, 5000.0))


@settings(max_examples=60)
@given(move=moves)
def test_move_limits_and_end(move: Move) -> None:
    ts = np.linspace(0.0, move.duration, 2001)
    ref = Reference()
    v = np.empty_like(ts)
    a = np.empty_like(ts)
    j = np.empty_like(ts)
    for i, t in enumerate(ts):
        move.sample_into(float(t), ref)
        v[i], a[i], j[i] = ref.v, ref.a, ref.j
        # Monotone: a rest-to-rest move never goes backwards.
        assert ref.v * math.copysign(1, move.distance) >= -1e-12
    tol = 1 + 1e-9
    assert np.max(np.abs(v)) <= move.vmax * tol
    assert np.max(np.abs(a)) <= move.amax * tol
    assert np.max(np.abs(j)) <= move.jmax * tol
    # The last segment's own integration lands at the distance, at rest.
    end = move.sample(move.duration * (1 - 1e-12))
    assert end.x == pytest.approx(move.distance, rel=1e-6, abs=1e-12)
    # Sampled duration * 1e-12 before the end, so a can still be up to jmax times that.
    assert abs(end.v) < 1e-6 * move.vmax + 1e-12
    assert abs(end.a) < 1e-6 * move.amax + 10 * move.jmax * move.duration * 1e-12
    final = move.sample(move.duration + 1.0)
    assert (final.x, final.v, final.a) == (move.distance, 0.0, 0.0)


@settings(max_examples=60)
@given(move=moves, frac=st.floats(0.0, 1.0))
def test_move_derivatives(move: Move, frac: float) -> None:
    t = frac * move.duration
    # j jumps at the segment boundaries (some segments are shorter than the stencil).
    assume(min(abs(t - tb) for tb in move._t + [move.duration]) >= 10 * H)
    assume(t < move.duration - 10 * H)
    lo, mid, hi = move.sample(t - H), move.sample(t), move.sample(t + H)
    assert (hi.x - lo.x) / (2 * H) == pytest.approx(mid.v, rel=1e-5, abs=1e-7 * move.vmax)
    assert (hi.v - lo.v) / (2 * H) == pytest.approx(mid.a, rel=1e-5, abs=1e-6 * move.amax)
    assert (hi.a - lo.a) / (2 * H) == pytest.approx(mid.j, rel=1e-5, abs=1e-6 * move.jmax)


@pytest.mark.parametrize("distance, reaches_v, reaches_a", [
    (0.1, True, True),      # long move: all seven segments
    (0.04, False, True),    # vmax not reached: no cruise
    (0.0005, False, False),  # amax not reached either
])
def test_move_short_cases(distance: float, reaches_v: bool, reaches_a: bool) -> None:
    move = Move(distance, vmax=0.5, amax=5.0, jmax=100.0)
    ts = np.linspace(0, move.duration, 5001)
    peak_v = max(move.sample(float(t)).v for t in ts)
    peak_a = max(move.sample(float(t)).a for t in ts)
    assert (peak_v > 0.5 * (1 - 1e-6)) == reaches_v
    assert (peak_a > 5.0 * (1 - 1e-6)) == reaches_a
    assert move.sample(move.duration).x == distance


def write_csv(path, ts, xs, header: bool = True) -> str:
    lines = (["t,x"] if header else []) + [f"{t!r},{x!r}" for t, x in zip(ts, xs)]
    path.write_text("\n".join(lines) + "\n")
    return str(path)


def test_profile_matches_scipy_clamped_spline(tmp_path) -> None:
    from scipy.interpolate import CubicSpline

    ts = [0.0, 0.1, 0.25, 0.3, 0.6, 1.0]
    xs = [0.02, 0.03, 0.07, 0.06, 0.1, 0.1]
    prof = parse(f"profile:file={write_csv(tmp_path / 'p.csv', ts, xs)}")
    ref = CubicSpline(ts, np.array(xs) - xs[0], bc_type="clamped")
    for t in np.linspace(0.001, 0.999, 97):
        r = prof.sample(float(t))
        assert r.x == pytest.approx(float(ref(t)), abs=1e-12)
        assert r.v == pytest.approx(float(ref(t, 1)), abs=1e-9)
        assert r.a == pytest.approx(float(ref(t, 2)), abs=1e-7)
        assert r.j == pytest.approx(float(ref(t, 3)), abs=1e-5)
    assert prof.sample(0.0).x == 0.0 and prof.sample(5.0).x == pytest.approx(0.08)


@given(n=st.integers(2, 30), seed=st.integers(0, 2**32 - 1), frac=st.floats(0.01, 0.99))
def test_profile_derivatives(n: int, seed: int, frac: float) -> None:
    rng = np.random.default_rng(seed)
    ts = np.cumsum(rng.uniform(0.05, 0.3, n)).tolist()
    xs = rng.uniform(-0.1, 0.1, n).tolist()
    prof = Profile.__new__(Profile)  # the spline without a file
    prof.fit(ts, xs)
    t = ts[0] + frac * (ts[-1] - ts[0])
    if min(abs(t - tk) for tk in ts) < 10 * H:
        return
    lo, mid, hi = prof.sample(t - H), prof.sample(t), prof.sample(t + H)
    assert (hi.x - lo.x) / (2 * H) == pytest.approx(mid.v, rel=1e-4, abs=1e-5)
    assert (hi.v - lo.v) / (2 * H) == pytest.approx(mid.a, rel=1e-4, abs=1e-3)
    assert (hi.a - lo.a) / (2 * H) == pytest.approx(mid.j, rel=1e-4, abs=1e-1)
    # Interpolating, and at rest at both ends.
    for tk, xk in zip(ts[:-1], xs[:-1]):
        assert prof.sample(tk + 1e-12).x == pytest.approx(xk, abs=1e-9)
    assert abs(prof.sample(ts[0] + 1e-9).v) < 1e-6 and abs(prof.sample(ts[-1] - 1e-9).v) < 1e-6


@pytest.mark.parametrize("content, reason", [
    ("t,x\n0,0\n", "at least 2 rows"),
    ("".join(f"{k},0\n" for k in range(100_001)), "100001 rows of t,x, more than the 100000 taken"),
    ("t,x\n0,0\n0.1\n", "expected 2 columns"),
    ("t,x\n0,0\n0.1,abc\n", "not a number"),
    ("0,0\n0.2,1\n0.1,2\n", "must increase strictly"),
    ("0,0\n0.1,nan\n", "finite"),
])
def test_profile_malformed(tmp_path, content: str, reason: str) -> None:
    path = tmp_path / "bad.csv"
    path.write_text(content)
    with pytest.raises(CommandError, match=reason) as info:
        parse(f"profile:file={path}")
    assert "file" in str(info.value) and "\n" not in str(info.value)


def test_disturbance_strings() -> None:
    fw = parse("sine:amplitude=5,frequency=2.5,offset=5")  # Fw = 5 + 5 sin(5 pi t) N
    for t in (0.0, 0.1, 0.33):
        assert fw.sample(t).x == pytest.approx(5 + 5 * math.sin(5 * math.pi * t))
    knock = parse("impulse:magnitude=20,time=0.5,width=0.02")
    assert [knock.sample(t).x for t in (0.49, 0.5, 0.51, 0.52)] == [0.0, 20.0, 20.0, 0.0]
    assert parse("const:value=-3").sample(7.0).x == -3.0


@pytest.mark.parametrize("text, needle", [
    ("sien:frequency=2", "did you mean 'sine'"),
    ("move:vmax=0", "vmax: must be > 0"),
    ("sine:frequency=-2", "frequency: must be > 0"),
    ("sine:freqency=2", "did you mean 'frequency'"),
    ("ramp:slope=fast", "slope: must be a number"),
    ("ramp:slope=nan", "slope: must be finite"),
    ("chirp:duration=0", "duration: must be > 0"),
    ("profile:file=/no/such/file.csv", "No such file"),
    ("profile", "file: missing required key"),
    ("step:height", "expected key=value"),
])
def test_parser_errors_name_the_spec_and_key(text: str, needle: str) -> None:
    with pytest.raises(CommandError) as info:
        parse(text)
    msg = str(info.value)
    assert needle in msg and repr(text) in msg and "\n" not in msg


def _value_strategy(f: dataclasses.Field) -> st.SearchStrategy[float]:
    meta = f.metadata
    lo = meta["gt"] if meta["gt"] is not None else meta["ge"]
    lo = -1e3 if lo is None else max(lo, 1e-3) if meta["gt"] is not None else lo
    return st.floats(lo, lo + 1e3, allow_nan=False)


# The kinds of this module (others, such as commissioning's multisine, register themselves too
# and have constraints between their keys that this generator does not know).
NUMERIC_KINDS = [k for k, cls in KINDS.items() if cls.__module__ == "pneuservo.trajectory" and k != "profile"]


@st.composite
def specs(draw) -> tuple[str, str, dict[str, float]]:
    kind = draw(st.sampled_from(NUMERIC_KINDS))
    fields = dataclasses.fields(KINDS[kind])
    chosen = draw(st.lists(st.sampled_from(fields), unique_by=lambda f: f.name))
    values = {f.name: draw(_value_strategy(f)) for f in chosen}
    if kind == "move" and abs(values.get("distance", 0.1)) > 10:
        values["distance"] = 0.1
    pad = draw(st.sampled_from(["", " ", "  "]))
    body = ",".join(f"{pad}{k}{pad}={pad}{v!r}" for k, v in values.items())
    return kind, f"{pad}{kind.upper() if draw(st.booleans()) else kind}:{body}", values


@given(specs())
def test_parser_round_trip(spec_: tuple[str, str, dict[str, float]]) -> None:
    kind, text, values = spec_
    traj = parse(text)
    assert type(traj) is KINDS[kind]
    for f in dataclasses.fields(traj):
        assert getattr(traj, f.name) == values.get(f.name, f.default)
    assert parse(traj.to_spec()) == traj


def _expect_only_command_error(text: str) -> None:
    try:
        traj = parse(text)
    except CommandError as exc:
        assert "\n" not in str(exc)
    else:
        traj.sample(0.1)


@given(st.text(max_size=60))
def test_parser_garbage_raises_only_command_error(text: str) -> None:
    _expect_only_command_error(text)


@given(kind=st.sampled_from(list(KINDS)), tail=st.text(alphabet="=,:.-+e0123456789abfinx _", max_size=40))
def test_parser_near_miss_garbage(kind: str, tail: str) -> None:
    _expect_only_command_error(f"{kind}:{tail}")


def test_profile_reads_regular_files_only_and_never_blocks(tmp_path) -> None:
    """A FIFO with no writer would block open() and read() for ever: the service's single
    thread reads profiles, so every kind of non-regular file is refused in one line."""
    import os
    import signal

    fifo = tmp_path / "fifo.csv"
    os.mkfifo(fifo)
    big = tmp_path / "big.csv"
    big.write_text("0,0\n" * (1 << 20) + "1,1\n")  # 4 MiB + 4 bytes
    cases = [(fifo, "is a FIFO"), (tmp_path, "is a directory"), ("/dev/zero", "is a character device"),
             (big, "larger than 4194304 bytes")]
    old = signal.signal(signal.SIGALRM, lambda *_: pytest.fail("the profile reader blocked"))
    signal.alarm(10)
    try:
        for path, reason in cases:
            with pytest.raises(CommandError) as info:
                parse(f"profile:file={path}")
            assert reason in str(info.value) and "\n" not in str(info.value)
            assert "only a regular file" in str(info.value) or "larger" in str(info.value)
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def test_profile_errors_never_quote_the_file(tmp_path) -> None:
    """The daemon reads a profile with its own rights and sends the refusal to the client:
    a file that is not a profile must not come back in the message."""
    secret = tmp_path / "secret"
    secret.write_text("root:SECRET-HASH:19000:0:99999:7:::\n")
    with pytest.raises(CommandError) as info:
        parse(f"profile:file={secret}")
    assert "SECRET" not in str(info.value) and "expected 2 columns" in str(info.value)
    secret.write_text("0,0\nSECRET,1\n")
    with pytest.raises(CommandError) as info:
        parse(f"profile:file={secret}")
    assert "SECRET" not in str(info.value) and "not a number" in str(info.value)
