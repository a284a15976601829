"""Frequency response: the model against the data's empirical transfer function, and the loops.

ETFE: Welch spectra over segments of ``nperseg`` samples (Hann window, half overlap). In
closed loop the direct estimate P_ux / P_uu is biased wherever the measurement noise feeds
back into u; with the reference recorded the estimate is the ratio of cross spectra with
the reference, G = P_rx / P_ru, which the noise does not bias (the indirect spectral
estimate: Akaike 1967; Ljung, System Identification, 1999, sec. 13.5). Coherence of r with
x tells where it can be trusted.

Loops, each law's linearisation, with ideal feedback (x2 = s x, x3 = s^2 x; the estimator
is left out) and the model as the plant, plus the control period's half-sample hold
delay exp(-s dt/2):
- PID: C(s) = kp + ki/s + kd s/(tau_d s + 1) on the measurement (its derivative is filtered);
- DSC: linear in the states and the reference once the model is exact, so it needs no
  operating point: with x1d = 0 the surfaces give u = -C(s) x (``dsc_feedback``);
- MDSC: its linearisation about the nominal estimates (th^ = th0, beta^ = A/K1, D^ = 0) with
  the adaptation frozen is DSC's with the same k and tau.
Reported: gain crossover and phase margin, phase crossover and gain margin, the peak
sensitivity |S|max, and the -3 dB bandwidth of T = L/(1 + L).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import optimize, signal

from pneuservo.commission import identify as idm
from pneuservo.commission.identify import Recording
from pneuservo.model import Coefficients


@dataclass(frozen=True)
class ETFE:
    f: np.ndarray  # Hz
    G: np.ndarray  # complex, m/Pa
    coherence: np.ndarray
    method: str


def etfe(rec: Recording, nperseg: int = 2000) -> ETFE:
    fs = 1.0 / rec.dt
    nperseg = min(nperseg, rec.x.size)
    x, u = rec.x - rec.x.mean(), rec.u - rec.u.mean()
    kw = dict(fs=fs, nperseg=nperseg, window="hann")
    if rec.x_ref is not None and np.ptp(rec.x_ref) > 0:
        r = rec.x_ref - rec.x_ref.mean()
        f, Prx = signal.csd(r, x, **kw)
        _, Pru = signal.csd(r, u, **kw)
        _, coh = signal.coherence(r, x, **kw)
        _, Pin = signal.welch(r, **kw)
        G, method = Prx / Pru, "P_rx / P_ru (closed loop, via the reference)"
    else:
        f, Pux = signal.csd(u, x, **kw)
        _, Puu = signal.welch(u, **kw)
        _, coh = signal.coherence(u, x, **kw)
        G, method, Pin = Pux / Puu, "P_ux / P_uu (biased in closed loop: no reference recorded)", Puu
    # Only bins the excitation reached: elsewhere a high coherence is leakage or noise.
    coh = np.where(Pin > 1e-4 * Pin.max(), coh, 0.0)
    keep = f > 0
    return ETFE(f[keep], G[keep], coh[keep], method)


def plant_response(c: Coefficients, f: np.ndarray) -> np.ndarray:
    s = 2j * np.pi * f
    return c.K1 / (c.A * s**3 + c.B * s**2 + c.C * s)


def pid_feedback(g, f: np.ndarray) -> np.ndarray:
    s = 2j * np.pi * f
    return g.kp + g.ki / s + g.kd * s / (g.tau_d * s + 1.0)


def dsc_feedback(c: Coefficients, g, f: np.ndarray) -> np.ndarray:
    """C(s) with u = -C(s) x for DSC (eqs 21-27) at x1d = 0, ideal feedback."""
    s = 2j * np.pi * f
    x = 1.0
    a2 = -g.k1 * x
    x2d = a2 / (g.tau2 * s + 1.0)
    S2 = s * x - x2d
    a3 = -g.k2 * S2 + s * x2d
    x3d = a3 / (g.tau3 * s + 1.0)
    S3 = s * s * x - x3d
    u = (c.A / c.K1) * (-g.k3 * S3 + (c.C / c.A) * s * x + (c.B / c.A) * s * s * x + s * x3d)
    return -u


@dataclass(frozen=True)
class Margins:
    crossover: float  # Hz, |L| = 1
    phase_margin: float  # deg
    phase_crossover: float  # Hz, arg L = -180 deg (nan if none)
    gain_margin: float  # dB (inf if no phase crossover)
    peak_sensitivity: float  # max |1/(1 + L)|
    bandwidth: float  # Hz, |T| first drops below -3 dB


def _cross(f: np.ndarray, y: np.ndarray, level: float) -> int | None:
    """Index i of the first downward crossing y[i] >= level > y[i+1]."""
    idx = np.nonzero((y[:-1] >= level) & (y[1:] < level))[0]
    return int(idx[0]) if idx.size else None


def _interp(f: np.ndarray, y: np.ndarray, i: int, level: float) -> float:
    lf = np.log(f[i:i + 2])
    return float(np.exp(np.interp(level, y[i:i + 2][::-1], lf[::-1])))


def margins(f: np.ndarray, L: np.ndarray) -> Margins:
    mag = 20 * np.log10(np.abs(L))
    ph = np.degrees(np.unwrap(np.angle(L)))
    # The integrators put the low-frequency phase near -180 deg or below; take the branch
    # where the phase at the lowest frequency lies in (-360, 0].
    ph -= 360.0 * math.ceil(ph[0] / 360.0)
    i = _cross(f, mag, 0.0)
    fc = _interp(f, mag, i, 0.0) if i is not None else math.nan
    pm = float(180.0 + np.interp(np.log(fc), np.log(f), ph)) if i is not None else math.nan
    # Phase crossover above the gain crossover: where the phase falls through -180 deg.
    j = _cross(f, ph, -180.0) if i is None else None
    if i is not None:
        above = np.nonzero(f > fc)[0]
        k = _cross(f[above], ph[above], -180.0) if above.size > 1 else None
        j = None if k is None else int(above[k])
    fp = _interp(f, ph, j, -180.0) if j is not None else math.nan
    gm = float(-np.interp(np.log(fp), np.log(f), mag)) if j is not None else math.inf
    T = L / (1.0 + L)
    tdb = 20 * np.log10(np.abs(T))
    b = _cross(f, tdb, -3.0)
    return Margins(fc, pm, fp, gm, float(np.max(np.abs(1.0 / (1.0 + L)))),
                   _interp(f, tdb, b, -3.0) if b is not None else math.nan)


def loops(c: Coefficients, gains: dict, dt: float, f: np.ndarray) -> dict[str, np.ndarray]:
    """L(j 2 pi f) for each law in ``gains`` (kind -> gains) that has a linearisation."""
    G = plant_response(c, f) * np.exp(-1j * np.pi * f * dt)  # exp(-s dt / 2)
    out = {}
    for kind, g in gains.items():
        if kind == "pid":
            out[kind] = pid_feedback(g, f) * G
        elif kind in ("dsc", "mdsc"):
            out[kind] = dsc_feedback(c, g, f) * G
    return out


def report(c: Coefficients, gains: dict, dt: float, data: ETFE | None = None,
           f: np.ndarray | None = None) -> tuple[list[str], dict[str, Margins]]:
    f = np.logspace(-1, math.log10(0.45 / dt), 800) if f is None else f
    lines = [f"plant model: natural frequency {c.natural_frequency / (2 * math.pi):.2f} Hz, damping {c.damping:.3f}"]
    if data is not None:
        band = (data.coherence > 0.8) & (data.f < 0.45 / dt)
        if np.any(band):
            model = plant_response(c, data.f[band])
            err = np.abs(20 * np.log10(np.abs(data.G[band] / model)))
            lines.append(f"ETFE ({data.method}): {int(band.sum())} bins with coherence > 0.8 in "
                         f"{data.f[band].min():.2f}-{data.f[band].max():.2f} Hz; |model/data| within "
                         f"{np.median(err):.2f} dB (median), {np.max(err):.2f} dB (max)")
        else:
            lines.append(f"ETFE ({data.method}): no bin with coherence > 0.8")
    res = {}
    for kind, L in loops(c, gains, dt, f).items():
        m = margins(f, L)
        res[kind] = m
        lines.append(f"{kind}: crossover {m.crossover:.2f} Hz, phase margin {m.phase_margin:.1f} deg, "
                     f"gain margin {m.gain_margin:.1f} dB at {m.phase_crossover:.2f} Hz, |S|max "
                     f"{m.peak_sensitivity:.2f}, closed-loop bandwidth {m.bandwidth:.2f} Hz")
    return lines, res


def plot(path, c: Coefficients, gains: dict, dt: float, data: ETFE | None = None, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    f = np.logspace(-1, math.log10(0.45 / dt), 800)
    fig, ax = plt.subplots(2, 2, figsize=(11, 7), sharex="col")
    G = plant_response(c, f)
    ax[0][0].semilogx(f, 20 * np.log10(np.abs(G)), "k", label="model")
    ax[1][0].semilogx(f, np.degrees(np.unwrap(np.angle(G))), "k")
    if data is not None:
        ok = data.coherence > 0.8
        ax[0][0].semilogx(data.f, 20 * np.log10(np.abs(data.G)), ".", color="0.7", ms=3, label="ETFE")
        ax[0][0].semilogx(data.f[ok], 20 * np.log10(np.abs(data.G[ok])), ".", ms=3, label="ETFE, coherence > 0.8")
        ph = np.degrees(np.unwrap(np.angle(data.G)))
        ph -= 360.0 * np.round((ph[0] - np.degrees(np.angle(plant_response(c, data.f[:1])))[0]) / 360.0)
        ax[1][0].semilogx(data.f[ok], ph[ok], ".", ms=3)
    ax[0][0].set_title("plant x/u [m/Pa]")
    ax[0][0].legend(fontsize=8)
    for kind, L in loops(c, gains, dt, f).items():
        T = L / (1 + L)
        ax[0][1].semilogx(f, 20 * np.log10(np.abs(L)), label=f"L {kind}")
        ax[0][1].semilogx(f, 20 * np.log10(np.abs(T)), "--", label=f"T {kind}")
        ax[1][1].semilogx(f, np.degrees(np.unwrap(np.angle(L))), label=kind)
    ax[0][1].axhline(0, color="k", lw=0.5)
    ax[0][1].set_ylim(-60, 60)
    ax[0][1].set_title("loops L = C G, closed loop T = L/(1+L)")
    ax[0][1].legend(fontsize=8)
    ax[1][1].axhline(-180, color="k", lw=0.5)
    for a in ax.flat:
        a.grid(True, which="both", alpha=0.3)
    ax[0][0].set_ylabel("magnitude [dB]")
    ax[1][0].set_ylabel("phase [deg]")
    ax[1][0].set_xlabel("f [Hz]")
    ax[1][1].set_xlabel("f [Hz]")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def identify_frequency(rec: Recording, prior: Coefficients, holdout: float = 0.3, segment: float = 2.0,
                       lag: bool = True, nperseg: int = 2000, min_coherence: float = 0.8) -> idm.Fit:
    """Fit the model to the closed-loop ETFE of the estimation part (frequency-domain PEM).

    Minimises sum_k |log(G_k / M(j w_k))|^2 (log-magnitude and phase) over the bins where the
    reference's coherence with x exceeds ``min_coherence``, M = lam e^(-s dt/2) / ((tau_r s + 1)
    (s^3 + b s^2 + c s)). G = P_rx / P_ru is consistent in closed loop whatever feeds back
    into u, and averaging over the spectrum's segments is what a describing function does
    to the nonlinear plant's amplitude-dependent response: at large amplitude this recovers
    the fast-stroke linearisation where the time-domain output error cannot (a stiction stop
    or a valve switch derails a whole simulated segment). ``lag`` fits tau_r, the regulator's
    lag (plant.md: 10-50 ms), which the paper's model and the linearisation leave out.
    Frequency-domain identification: Pintelon & Schoukens, System Identification, a Frequency
    Domain Approach, 2012, ch. 7-9; log least squares: ibid. sec. 7.2.5.
    """
    n = rec.x.size
    n_est = int(round(n * (1.0 - holdout)))
    est, val = rec.part(0, n_est), rec.part(n_est, n)
    if est.x_ref is None or np.ptp(est.x_ref) <= 0:
        raise ValueError(f"recording {rec.source!r}: the frequency-domain fit needs the reference x_ref")
    data = etfe(est, nperseg)
    dt = rec.dt
    ok = (data.coherence > min_coherence) & (data.f < 0.45 / dt)
    if ok.sum() < 8:
        raise ValueError(f"recording {rec.source!r}: only {int(ok.sum())} bins with coherence > {min_coherence}")
    s = 2j * np.pi * data.f[ok]
    G = data.G[ok]

    def resid(th: np.ndarray) -> np.ndarray:
        lam, b, c = np.exp(th[:3])
        M = lam * np.exp(-s * dt / 2) / (s**3 + b * s**2 + c * s)
        if lag:
            M = M / (1.0 + s * np.exp(th[3]))
        r = G / M
        return np.concatenate([np.log(np.abs(r)), np.angle(r)])

    x0 = np.log([prior.lam, prior.B / prior.A, prior.C / prior.A] + ([0.01] if lag else []))
    sol = optimize.least_squares(resid, x0, method="lm")
    e = sol.fun
    p = sol.x.size
    s2 = float(e @ e) / max(e.size - p, 1)
    try:
        cov = s2 * np.linalg.inv(sol.jac.T @ sol.jac)
        sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    except np.linalg.LinAlgError:
        sd = np.full(p, np.inf)
    tau_r = float(np.exp(sol.x[3])) if lag else 0.0
    theta = sol.x[:3]
    seg = max(int(round(segment / dt)), 200)
    # The time-domain checks of the same model (lag included): held-out NRMSE and whiteness.
    e_est = idm.segment_response(theta, est, idm._segments(est.x.size, seg), 0, False, tau_r) - est.x
    val_model = idm.segment_response(theta, val, idm._segments(val.x.size, seg), 0, False, tau_r)
    lam, b, c = (float(v) for v in np.exp(theta))
    notes = ["K2 not identifiable by the frequency-domain fit; the prior's K2 is written",
             f"{int(ok.sum())} ETFE bins in {data.f[ok].min():.2f}-{data.f[ok].max():.2f} Hz; "
             f"log-spectral residual RMS {math.sqrt(s2):.3f}"]
    return idm.Fit(lam=lam, b=b, c=c, kap=None, rel_std={"K1/A": float(sd[0]), "B/A": float(sd[1]), "C/A": float(sd[2])},
                   A=prior.A, K2_prior=prior.K2, delay=0, nrmse_fit=idm.nrmse(est.x, est.x + e_est),
                   nrmse_holdout=idm.nrmse(val.x, val_model), whiteness=idm.whiteness(e_est),
                   sigma=math.sqrt(float(e_est @ e_est) / e_est.size), n_est=est.x.size, n_holdout=val.x.size,
                   segment=seg * dt, notes=notes, method="frequency-domain fit to the closed-loop ETFE"
                   + (" with an actuator lag" if lag else ""), tau_r=tau_r if lag else None)
