"""Closed-loop identification of the paper's model x = K1/(A s^3 + B s^2 + C s) u - K2/(...) Fw.

Only the ratios are identifiable from motion: dividing by A,

    G_u(s) = lam / (s^3 + b s^2 + c s),   lam = K1/A, b = B/A, c = C/A,   G_F(s) = kap / (...), kap = K2/A.

Coefficients are written with A fixed to the prior model's A (the config's axis model,
m V10 r for the physical default), which is what mid_stroke_linearisation does too, so
the numbers compare directly. kap (K2) is identified only when the recording holds a known,
varying force Fw (a simulated or a rig run with a load cell); otherwise K2 is reported as
not identifiable and the prior's K2 is written.

Method: the direct prediction-error method with an output-error model (noise model H = 1),
on the recorded u -> x, with the free integrator inside the model. In closed loop u is
correlated with the measurement noise through the feedback, which biases the methods that
treat u as noise-free and the noise as anything but what it is (least squares on a
regression of numerically differentiated, noisy x). The direct PEM stays consistent in
closed loop when the true system, *including its noise model*, is in the model set and the
loop has a delay (Ljung, System Identification, 2nd ed. 1999, sec. 13.4; Forssell & Ljung,
"Closed-loop identification revisited", Automatica 35, 1999): here the position sensor's
noise is white (and its quantisation nearly so), so H0 = 1 is in the set, and the
zero-order hold gives the one-sample delay. The model is simulated with the exact ZOH
discretisation, u[k] held over [t_k, t_k+1] (sim.run's convention; an extra integer delay
of 0..max_delay samples is searched for recordings whose u is logged later).

An integrating model simulated over a long record drifts with any unmodelled offset (a
friction force, a load): the record is cut in segments of ``segment`` seconds, each with
its own initial state (x, x', x''), which enters the output linearly and is eliminated by
linear least squares at every evaluation (variable projection, Golub & Pereyra 1973).
The three log-ratios are then found by Gauss-Newton/Levenberg-Marquardt
(scipy.optimize.least_squares), started from a state-variable-filter instrumental-variable
estimate (Young's SVF with the reference's filtered derivatives as instruments: they are
correlated with the regressors and not with the noise; Gilson, Garnier, Young & Van den Hof,
"Instrumental variable methods for closed-loop continuous-time model identification", 2008)
and from the prior model, keeping the better.

Fit report: NRMSE = ||x - x_model|| / ||x - mean(x)|| on the held-out last ``holdout`` of
the record (the model simulated on that segment's own u, initial states fitted as in
estimation); whiteness of the estimation residual (normalised autocorrelation at lags
1..25 against the 95 % band +-1.96/sqrt(N), and the Ljung-Box Q); and the parameter
covariance s^2 (J^T J)^-1 from the Jacobian at the optimum. That covariance assumes white
residuals: where the whiteness test fails (the nonlinear plant), it is optimistic.

On the nonlinear plant this time-domain fit fails (stiction and valve switching derail whole
segments); frequency.identify_frequency, a fit to the closed-loop ETFE with an actuator lag,
is the method there (docs/commissioning.md has the numbers).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import linalg, optimize, signal, stats

from pneuservo.model import Coefficients

LAGS = 25


@dataclass(frozen=True)
class Recording:
    """What identification needs from a run: t [s], u [Pa], x [m]; x_ref and Fw when recorded."""

    t: np.ndarray
    u: np.ndarray
    x: np.ndarray
    x_ref: np.ndarray | None = None
    Fw: np.ndarray | None = None
    source: str = ""

    @property
    def dt(self) -> float:
        return float(np.median(np.diff(self.t)))

    def part(self, lo: int, hi: int) -> "Recording":
        pick = (lambda a: None if a is None else a[lo:hi])
        return Recording(self.t[lo:hi], self.u[lo:hi], self.x[lo:hi], pick(self.x_ref), pick(self.Fw), self.source)

    @property
    def force_known(self) -> bool:
        return self.Fw is not None and bool(np.ptp(self.Fw) > 1e-9)


@dataclass(frozen=True)
class Whiteness:
    lags: int
    band: float  # 95 % band of the normalised autocorrelation
    outside: int  # lags (of 1..lags) outside the band
    max_abs: float
    ljung_box_q: float
    p_value: float  # of Q under whiteness (chi2 with `lags` dof)

    @property
    def white(self) -> bool:
        return self.p_value >= 0.05


@dataclass(frozen=True)
class Fit:
    lam: float  # K1/A [m/(s^3 Pa)]
    b: float  # B/A [1/s]
    c: float  # C/A [1/s^2]
    kap: float | None  # K2/A [m/(s^3 N)], None when not identifiable
    rel_std: dict[str, float]  # one-sigma relative uncertainty of each ratio (from the Jacobian)
    A: float  # the normalisation
    K2_prior: float
    delay: int  # extra samples between the recorded u and its effect
    nrmse_fit: float
    nrmse_holdout: float
    whiteness: Whiteness
    sigma: float  # residual RMS [m]
    n_est: int
    n_holdout: int
    segment: float
    notes: list[str] = field(default_factory=list)
    method: str = "time-domain output error"
    tau_r: float | None = None  # an actuator lag fitted beside the paper's model [s], when asked for

    @property
    def ratios(self) -> dict[str, float]:
        out = {"K1/A": self.lam, "B/A": self.b, "C/A": self.c}
        if self.kap is not None:
            out["K2/A"] = self.kap
        return out

    @property
    def coefficients(self) -> Coefficients:
        K2 = self.kap * self.A if self.kap is not None else self.K2_prior
        return Coefficients(A=self.A, B=self.b * self.A, C=self.c * self.A, K1=self.lam * self.A, K2=K2)


def degenerate(fit: Fit) -> str:
    """Why a fit cannot be used as a model, or '': a ratio that is not finite and positive (C/A
    may be 0), or whose one-sigma uncertainty is not finite or over 1000 % (the data did not
    determine it; a merely poor fit, e.g. B/A +- 240 % from a 4 s run, is reported, not refused)."""
    for name, value in fit.ratios.items():
        if not math.isfinite(value) or value < 0 or (value == 0 and name != "C/A"):
            return f"{name} = {value:.3g} is not a finite positive value"
    for name, rel in fit.rel_std.items():
        if not math.isfinite(rel) or rel > 10.0:
            return f"{name} = {fit.ratios.get(name, math.nan):.3g} +- {rel * 100:.3g} %: the data do not determine it"
    return ""


def discretise(lam: float, b: float, c: float, dt: float, tau_r: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """ZOH discretisation of lam / ((tau_r s + 1)(s^3 + b s^2 + c s)): (numerator, denominator) in z^-1.

    tau_r = 0 is the paper's model; tau_r > 0 puts a first-order regulator lag in front.
    Phi = expm(Ac dt) and Gamma from one matrix exponential of the augmented system. The
    numerator comes from the Markov parameters h_k = c Phi^(k-1) Gamma (num = den * h,
    truncated): subtracting two characteristic polynomials instead (the determinant lemma)
    cancels all but 6 digits with poles this close to z = 1, which makes the fit's
    finite-difference Jacobian noise. Also cheaper than scipy.signal.cont2discrete.
    """
    n = 4 if tau_r > 0 else 3
    M = np.zeros((n + 1, n + 1))
    M[0, 1] = M[1, 2] = 1.0
    M[2, 1], M[2, 2] = -c, -b
    if n == 4:  # the lag's output p drives x3' = lam p - ...
        M[2, 3], M[3, 3], M[3, 4] = lam, -1.0 / tau_r, 1.0 / tau_r
    else:
        M[2, 3] = lam
    E = linalg.expm(M * dt)
    Phi, g = E[:n, :n], E[:n, n]
    den = np.poly(Phi)
    h = np.empty(n)
    for k in range(n):
        h[k] = g[0]
        g = Phi @ g
    num = np.zeros(n + 1)
    for k in range(1, n + 1):
        num[k] = sum(den[j] * h[k - 1 - j] for j in range(k))
    return num, den


def _segments(n: int, length: int) -> list[tuple[int, int]]:
    count = max(1, n // max(length, 1))
    edges = np.linspace(0, n, count + 1).astype(int)
    return list(zip(edges[:-1], edges[1:]))


def _shift(u: np.ndarray, delay: int) -> np.ndarray:
    return u if delay == 0 else np.concatenate([np.full(delay, u[0]), u[:-delay]])


def segment_response(theta: np.ndarray, rec: Recording, bounds: list[tuple[int, int]], delay: int,
                     with_force: bool, tau_r: float = 0.0) -> np.ndarray:
    """The model's output on each segment: the forced response plus the free response that fits best."""
    lam, b, c = np.exp(theta[:3])
    num, den = discretise(1.0, b, c, rec.dt, tau_r)
    u = _shift(rec.u, delay)
    out = np.empty_like(rec.x)
    order = len(den) - 1
    for lo, hi in bounds:
        forced = lam * signal.lfilter(num, den, u[lo:hi])
        if with_force:
            forced -= theta[3] * signal.lfilter(num, den, rec.Fw[lo:hi])
        zero = np.zeros(hi - lo)
        free = np.column_stack([signal.lfilter(num, den, zero, zi=np.eye(order)[i])[0] for i in range(order)])
        x0, *_ = np.linalg.lstsq(free, rec.x[lo:hi] - forced, rcond=None)
        out[lo:hi] = forced + free @ x0
    return out


def svf_iv_start(rec: Recording, wf: float = 2 * math.pi * 15.0) -> np.ndarray | None:
    """Log-ratios from a state-variable filter, x''' + b x'' + c x' = lam u, by IV on the reference.

    The filter F(s) = wf^4/(s + wf)^4 gives the filtered signal's derivatives up to third
    order; the instruments are the filtered reference's (when recorded), else plain least
    squares. Returns None if the estimate is not physical (a start value only).
    """
    dt = rec.dt

    def derivs(sig: np.ndarray) -> list[np.ndarray]:
        out = []
        den = np.poly([-wf] * 4)
        for k in range(4):
            num = np.zeros(k + 1)
            num[0] = wf**4  # wf^4 s^k / (s + wf)^4: the k-th derivative of the filtered signal
            nd, dd, _ = signal.cont2discrete((num, den), dt, method="bilinear")
            out.append(signal.lfilter(np.squeeze(nd), dd, sig - sig[0]))
        return out

    y0, y1, y2, y3 = derivs(rec.x)
    uf = derivs(rec.u)[0]
    skip = int(0.2 / dt)  # the filters' start transient
    Phi = np.column_stack([-y2, -y1, uf])[skip:]
    Z = Phi
    if rec.x_ref is not None and np.ptp(rec.x_ref) > 0:
        r0, r1, r2, _ = derivs(rec.x_ref)
        Z = np.column_stack([-r2, -r1, r0])[skip:]
    try:
        b, c, lam = np.linalg.solve(Z.T @ Phi, Z.T @ y3[skip:])
    except np.linalg.LinAlgError:
        return None
    if min(b, c, lam) <= 0:
        return None
    return np.log([lam, b, c])


def whiteness(e: np.ndarray, lags: int = LAGS) -> Whiteness:
    e = e - e.mean()
    n = e.size
    r0 = float(e @ e)
    r = np.array([float(e[k:] @ e[:-k]) / r0 for k in range(1, lags + 1)])
    band = 1.96 / math.sqrt(n)
    q = n * (n + 2) * float(np.sum(r**2 / (n - np.arange(1, lags + 1))))
    return Whiteness(lags, band, int(np.sum(np.abs(r) > band)), float(np.max(np.abs(r))), q,
                     float(stats.chi2.sf(q, lags)))


def nrmse(x: np.ndarray, x_model: np.ndarray) -> float:
    return float(np.linalg.norm(x - x_model) / np.linalg.norm(x - x.mean()))


def identify(rec: Recording, prior: Coefficients, holdout: float = 0.3, segment: float = 2.0,
             max_delay: int = 2) -> Fit:
    """Fit lam, b, c (and kap when Fw is known) to ``rec``; see the module docstring."""
    n = rec.x.size
    if n < 500 or not (np.all(np.isfinite(rec.x)) and np.all(np.isfinite(rec.u))):
        raise ValueError(f"recording {rec.source!r}: need at least 500 finite samples of x and u, got {n}")
    if np.ptp(rec.u) <= 0:
        raise ValueError(f"recording {rec.source!r}: u is constant; nothing to identify")
    dt = rec.dt
    n_est = int(round(n * (1.0 - holdout)))
    est, val = rec.part(0, n_est), rec.part(n_est, n)
    seg = max(int(round(segment / dt)), 200)
    b_est, b_val = _segments(est.x.size, seg), _segments(val.x.size, seg)
    with_force = rec.force_known
    notes = []
    if not with_force:
        notes.append("K2 not identifiable: no known, varying force Fw in the recording; the prior's K2 is written")

    starts = [np.log([prior.lam, prior.B / prior.A, prior.C / prior.A])]
    iv = svf_iv_start(est)
    if iv is not None:
        starts.insert(0, iv)
    first = [(lambda th: segment_response(th, est, b_est, 0, with_force) - est.x)(
        np.append(s, prior.K2 / prior.A) if with_force else s) for s in starts]
    start = starts[int(np.argmin([float(r @ r) for r in first]))]
    x0 = np.append(start, prior.K2 / prior.A) if with_force else start
    best = None
    for delay in range(max_delay + 1):
        resid = (lambda th, d=delay: segment_response(th, est, b_est, d, with_force) - est.x)
        sol = optimize.least_squares(resid, x0, method="lm", x_scale="jac")
        if best is None or sol.cost < best[0].cost:
            best = (sol, delay)
    sol, delay = best
    theta = sol.x
    e = sol.fun
    p = theta.size
    dof = max(e.size - p - 3 * len(b_est), 1)
    s2 = float(e @ e) / dof
    J = sol.jac
    try:
        cov = s2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        cov = np.full((p, p), np.inf)
        notes.append("the Jacobian is singular: the excitation does not determine every ratio")
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    rel = {"K1/A": float(sd[0]), "B/A": float(sd[1]), "C/A": float(sd[2])}  # std of a log = relative std
    kap = None
    if with_force:
        kap = float(theta[3])
        rel["K2/A"] = float(sd[3] / abs(kap)) if kap != 0 else math.inf
        if kap < 0:
            notes.append(f"K2/A came out negative ({kap:.3g}); the force is too weak in this record, K2 not written")
            kap = None
    val_model = segment_response(theta, val, b_val, delay, with_force)
    est_model = est.x + e
    lam, b, c = (float(v) for v in np.exp(theta[:3]))
    return Fit(lam=lam, b=b, c=c, kap=kap, rel_std=rel, A=prior.A, K2_prior=prior.K2, delay=delay,
               nrmse_fit=nrmse(est.x, est_model), nrmse_holdout=nrmse(val.x, val_model),
               whiteness=whiteness(e), sigma=math.sqrt(float(e @ e) / e.size), n_est=est.x.size,
               n_holdout=val.x.size, segment=seg * dt, notes=notes)


def report(fit: Fit, reference: Coefficients | None = None, label: str = "reference") -> list[str]:
    """The fit as text lines; with ``reference``, each ratio's error against it."""
    lines = [f"model: K1/(A s^3 + B s^2 + C s), A fixed at {fit.A:.5g} (ratios are what motion identifies); "
             f"method: {fit.method}"]
    ref = {} if reference is None else {"K1/A": reference.lam, "B/A": reference.B / reference.A,
                                        "C/A": reference.C / reference.A, "K2/A": reference.K2 / reference.A}
    for name, value in fit.ratios.items():
        extra = f"   {label} {ref[name]:.5g} ({(value / ref[name] - 1) * 100:+.2f} %)" if name in ref else ""
        lines.append(f"  {name:5s} = {value:.5g}  +- {fit.rel_std[name] * 100:.2f} % (1 sigma){extra}")
    co = fit.coefficients
    lines.append(f"  coefficients: A={co.A:.5g} B={co.B:.5g} C={co.C:.5g} K1={co.K1:.5g} K2={co.K2:.5g}")
    lag = f", actuator lag {fit.tau_r * 1e3:.2f} ms (not part of the paper's model)" if fit.tau_r else ""
    lines.append(f"  natural frequency {co.natural_frequency / (2 * math.pi):.2f} Hz, damping {co.damping:.3f}, "
                 f"velocity gain {co.velocity_gain * 1e5:.3f} m/s per bar, extra delay {fit.delay} samples{lag}")
    w = fit.whiteness
    lines.append(f"fit: NRMSE {fit.nrmse_fit * 100:.2f} % on {fit.n_est} estimation samples, "
                 f"{fit.nrmse_holdout * 100:.2f} % on {fit.n_holdout} held-out samples "
                 f"(segments of {fit.segment:.2f} s), residual RMS {fit.sigma * 1e6:.2f} um")
    lines.append(f"residual whiteness: {w.outside}/{w.lags} lags outside +-{w.band:.4f}, max |r| {w.max_abs:.3f}, "
                 f"Ljung-Box Q {w.ljung_box_q:.1f}, p = {w.p_value:.3g} ({'white' if w.white else 'NOT white'})")
    lines += [f"note: {n}" for n in fit.notes]
    return lines


def from_columns(cols: dict[str, np.ndarray], source: str) -> Recording:
    missing = [k for k in ("t", "x", "u") if k not in cols]
    if missing:
        raise ValueError(f"{source}: missing column(s) {', '.join(missing)} (need t, x, u; x_ref and Fw optional)")
    get = (lambda k: np.asarray(cols[k], dtype=float) if k in cols else None)
    return Recording(get("t"), get("u"), get("x"), get("x_ref"), get("Fw"), source)


def load_recording(path: str) -> Recording:
    """A `pneuservo simulate` CSV (t,x_ref,x,u,...) or a daemon recording (telemetry.load)."""
    if str(path).endswith(".csv"):
        data = np.genfromtxt(path, delimiter=",", names=True)
        if data.dtype.names is None:
            raise ValueError(f"{path}: no header line")
        return from_columns({n: data[n] for n in data.dtype.names}, str(path))
    from pneuservo.daemon import telemetry  # imported here: only a daemon recording needs it

    data = telemetry.load(path)
    return from_columns({n: data[n] for n in data.dtype.names}, str(path))
