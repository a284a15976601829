"""Physical identification of the axis from its position and both chamber pressures.

The paper's linear fit (identify.py) sees the axis only through u -> x; a rig that measures
both chamber pressures gives its physics directly. With the cylinder's geometry from the data
sheet (areas, stroke, dead volumes) and the gas data (k, R, T0, p_atm), each piece of the
axis model is a regression of its own:

Force balance (plant.md, paper eq 1), linear in (m, K_v, F_c, F_load):

    p1 S1 - p2 S2 - p_atm (S1 - S2) = m x'' + K_v x' + F_c sign(x') + F_load

x' and x'' come from a non-causal Savitzky-Golay smoother (allowed offline), and the pressure
force is smoothed by the same filter, so both sides see one linear filter. Samples where the
piston is slower than ``v_min`` (stiction, the Stribeck drop), near an end or near a valve
switch are left out. F_load is every constant force: a load, gravity along the stroke.

Valve conductance from the exhaust side. Eq 7 solved for the mass flow into each chamber,

    m1' = (V1 p1' + k p1 S1 x') / (k R T0),    m2' = (V2 p2' - k p2 S2 x') / (k R T0),

and the venting chamber's flow is C rho0 p_i psi(p_atm / p_i) (ISO 6358, eqs 8-9): linear in
the sonic conductance C, with every other term measured.

Regulator. The feeding chamber's flow, with C now known, gives the regulator's output
pressure p_r by inverting the orifice law (the flow grows monotonically with the upstream
pressure). p_r follows the commanded set pressure through a first-order lag with a dead
band (plant.md); tau and the band are fitted by output error on the recovered p_r.

Breakaway: the net force (pressure force less F_load) at the moments a held piston breaks
free. Pressure-sensor offsets: a chamber that vents while the piston is at rest holds p_atm,
so its reading's mean there is p_atm plus the offset.

Each parameter has a 95 % interval. The smoothed residuals are correlated over the smoothing
window, so the regressions use a Newey-West (HAC) covariance with a Bartlett kernel over
twice the window instead of the white-noise s^2 (X'X)^-1, which would be optimistic by about
the window length. Each model is checked on the held-out last ``holdout`` of the record:
NRMSE = ||y - y_hat|| / ||y - mean(y)||, and a residual check (held-out residual RMS within
1.5 times the estimation residual's, and its mean within a fifth of its spread).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import optimize, signal, stats

from pneuservo.batch.plants import orifice
from pneuservo.model import Cylinder
from pneuservo.plant.nonlinear import RHO0

Z95 = stats.norm.ppf(0.975)
DEPARTURE = 0.02  # s past a release's detection, fitted for its start (Identification._release)


@dataclass(frozen=True)
class Recording:
    """What a commissioning run records, one sample per control period (SI, absolute Pa).

    ``p_set`` is the regulator set pressure that was commanded [Pa gauge] and ``valve`` the
    commanded valve side (+1: A feeds chamber 1, -1: B feeds chamber 2).
    """

    dt: float
    x: np.ndarray
    p1: np.ndarray
    p2: np.ndarray
    p_set: np.ndarray
    valve: np.ndarray

    def __len__(self) -> int:
        return len(self.x)


@dataclass(frozen=True)
class Known:
    """The data sheet: what identification takes as given."""

    cylinder: Cylinder = field(default_factory=Cylinder)
    p_atm: float = 1.01325e5
    p_supply: float = 7e5
    k: float = 1.4
    R: float = 287.0
    T0: float = 293.0
    valve_b: float = 0.3
    valve_r_laminar: float = 0.995


@dataclass(frozen=True)
class Options:
    window: float = 0.031  # s: Savitzky-Golay window (odd number of samples)
    v_min: float = 0.03  # m/s: slower samples are left out of the force balance (Stribeck)
    end_margin: float = 0.01  # m: samples this close to an end are left out
    switch_guard: float = 0.015  # s: left out after a valve switch (the spool is moving)
    holdout: float = 0.25  # the last fraction of the record, for validation
    drop_min: float = 2000.0  # Pa across the feeding valve: below, the flow's slope in p_r is too steep


@dataclass(frozen=True)
class Estimate:
    """One identified parameter with its 95 % interval."""

    name: str
    value: float
    lo: float
    hi: float
    unit: str

    @property
    def half_width(self) -> float:
        return 0.5 * (self.hi - self.lo)

    def as_dict(self) -> dict:
        return {"value": self.value, "ci95": [self.lo, self.hi], "unit": self.unit}


@dataclass(frozen=True)
class Check:
    """Held-out validation of one sub-model."""

    model: str
    nrmse: float
    residual_ok: bool
    samples: int

    def as_dict(self) -> dict:
        return {"nrmse": self.nrmse, "residual_ok": self.residual_ok, "samples": self.samples}


@dataclass
class Identified:
    estimates: dict[str, Estimate] = field(default_factory=dict)
    checks: dict[str, Check] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)  # why a parameter could not be identified
    traces: dict[str, np.ndarray] = field(default_factory=dict)  # measured against predicted, for plots

    def value(self, name: str) -> float:
        return self.estimates[name].value


def _smooth(y: np.ndarray, n: int, deriv: int, dt: float) -> np.ndarray:
    return signal.savgol_filter(y, n, 3, deriv=deriv, delta=dt, mode="interp")


def hac_ols(X: np.ndarray, y: np.ndarray, lags: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """OLS with a Newey-West covariance (Bartlett kernel over ``lags``): (beta, cov, residual)."""
    beta, *_ = np.linalg.lstsq(X, y, rcond=None)
    e = y - X @ beta
    Xe = X * e[:, None]
    S = Xe.T @ Xe
    for lag in range(1, min(lags, len(y) - 1) + 1):
        G = Xe[lag:].T @ Xe[:-lag]
        S += (1.0 - lag / (lags + 1.0)) * (G + G.T)
    XtX_inv = np.linalg.pinv(X.T @ X)
    return beta, XtX_inv @ S @ XtX_inv, e


def _estimates(names: tuple[str, ...], units: tuple[str, ...], beta: np.ndarray, cov: np.ndarray) -> dict[str, Estimate]:
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    return {n: Estimate(n, float(b), float(b - Z95 * s), float(b + Z95 * s), u)
            for n, u, b, s in zip(names, units, beta, sd)}


def _check(model: str, y_fit: np.ndarray, e_fit: np.ndarray, y_val: np.ndarray, yhat_val: np.ndarray) -> Check:
    e_val = y_val - yhat_val
    spread = float(np.std(y_val))
    nrmse = float(np.linalg.norm(e_val) / max(np.linalg.norm(y_val - np.mean(y_val)), 1e-300))
    rms_fit = float(np.sqrt(np.mean(e_fit**2))) if len(e_fit) else math.inf
    rms_val = float(np.sqrt(np.mean(e_val**2))) if len(e_val) else math.inf
    ok = bool(len(e_val) > 0 and rms_val <= 1.5 * rms_fit + 1e-12
              and abs(float(np.mean(e_val))) <= 0.2 * max(float(np.std(e_val)), 1e-12) + 0.02 * spread)
    return Check(model, nrmse, ok, int(len(y_val)))


class Identification:
    """Smoothed signals of one recording and the regressions on them."""

    def __init__(self, rec: Recording, known: Known, opt: Options | None = None) -> None:
        self.rec, self.known, self.opt = rec, known, opt or Options()
        n = int(round(self.opt.window / rec.dt)) | 1
        self.n_win = max(n, 5)
        dt = rec.dt
        self.v = _smooth(rec.x, self.n_win, 1, dt)
        self.a = _smooth(rec.x, self.n_win, 2, dt)
        self.xs = _smooth(rec.x, self.n_win, 0, dt)
        cyl = known.cylinder
        self.S1, self.S2 = cyl.S1, cyl.S2
        N = len(rec)
        self.split = int(N * (1.0 - self.opt.holdout))
        since = np.full(N, np.inf)
        last = -np.inf
        for i in range(1, N):  # time since the last valve switch
            if rec.valve[i] != rec.valve[i - 1]:
                last = i * dt
            since[i] = i * dt - last
        self.since_switch = since
        self.result = Identified()

    # --- pressure-sensor offsets ------------------------------------------------------

    def offsets(self, min_samples: int = 200) -> None:
        """A chamber's mean reading where it must hold p_atm, less p_atm: the sensor's offset.

        Both chambers hold p_atm at rest with the regulator at 0 (the drive disabled before
        the excitation, the rig in its safe output); a chamber that vents at rest does too.
        """
        rec, r = self.rec, self.result
        rest = (np.abs(self.v) < 2e-3) & (self.since_switch > 0.2)
        vented = np.zeros(len(rec))
        t_zero = 0.0
        for i, p in enumerate(rec.p_set.tolist()):  # time since the set pressure was last above 100 Pa
            t_zero = t_zero + rec.dt if p < 100.0 else 0.0
            vented[i] = t_zero
        both = rest & (vented > 0.3)
        for name, p, vent_side in (("p1_offset", rec.p1, -1), ("p2_offset", rec.p2, +1)):
            sel = both | (rest & (rec.valve == vent_side))
            if int(sel.sum()) < min_samples:
                r.problems.append(f"{name}: chamber {name[1]} never held p_atm at rest for {min_samples} samples")
                continue
            d = p[sel] - self.known.p_atm
            # The readings are correlated over the exhaust's time constant: count windows, not samples.
            sd = float(np.std(d)) / math.sqrt(max(len(d) / self.n_win, 1.0))
            m = float(np.median(d))
            r.estimates[name] = Estimate(name, m, m - Z95 * sd, m + Z95 * sd, "Pa")

    def pressures(self) -> tuple[np.ndarray, np.ndarray]:
        """The pressure readings with the identified offsets taken off."""
        r = self.result
        p1 = self.rec.p1 - (r.value("p1_offset") if "p1_offset" in r.estimates else 0.0)
        p2 = self.rec.p2 - (r.value("p2_offset") if "p2_offset" in r.estimates else 0.0)
        return p1, p2

    # --- force balance ----------------------------------------------------------------

    def force_balance(self) -> None:
        rec, opt, r = self.rec, self.opt, self.result
        p1, p2 = self.pressures()
        F_raw = p1 * self.S1 - p2 * self.S2 - self.known.p_atm * (self.S1 - self.S2)
        F = _smooth(F_raw, self.n_win, 0, rec.dt)
        L = self.known.cylinder.stroke
        sel = ((np.abs(self.v) > opt.v_min) & (self.xs > opt.end_margin) & (self.xs < L - opt.end_margin))
        X = np.column_stack([self.a, self.v, np.sign(self.v), np.ones_like(self.v)])
        fit, val = sel.copy(), sel.copy()
        fit[self.split:] = False
        val[:self.split] = False
        if fit.sum() < 10 * X.shape[1] or val.sum() < 10:
            r.problems.append(f"force balance: only {int(sel.sum())} moving samples faster than {opt.v_min} m/s")
            return
        beta, cov, e = hac_ols(X[fit], F[fit], 2 * self.n_win)
        r.estimates.update(_estimates(("mass", "K_v", "coulomb", "load"), ("kg", "N s/m", "N", "N"), beta, cov))
        r.checks["force"] = _check("force", F[fit], e, F[val], X[val] @ beta)
        m, K_v, F_c, F_load = beta
        a_hat = (F - K_v * self.v - F_c * np.sign(self.v) - F_load) / m
        r.checks["acceleration"] = _check("acceleration", self.a[fit], (self.a - a_hat)[fit], self.a[val], a_hat[val])
        r.traces.update({"t": np.arange(len(rec)) * rec.dt, "a_measured": self.a, "a_predicted": a_hat,
                         "force_selected": sel})
        self._breakaway(F_raw - F_load)

    def _breakaway(self, F_net: np.ndarray, min_hold: float = 0.1) -> None:
        """|F_net| where a piston held for ``min_hold`` starts to move, one value per release."""
        rec, r = self.rec, self.result
        dt = rec.dt
        F_net = _smooth(F_net, 5, 0, dt)
        held = np.abs(self.v) < 2e-3
        values = []
        i, N, n_hold = 0, len(rec), int(min_hold / dt)
        while i < N:
            if not held[i]:
                i += 1
                continue
            j = i
            while j < N and held[j]:
                j += 1
            if j - i >= n_hold and j < N:
                k = self._release(i, j)
                if k is not None:
                    values.append(abs(float(F_net[k])))
            i = j
        if len(values) < 2:
            r.problems.append(f"breakaway: {len(values)} releases from a hold of {min_hold} s (need 2)")
            return
        v = np.asarray(values)
        med = float(np.median(v))
        sd = float(np.std(v)) / math.sqrt(len(v)) if len(v) > 1 else med
        r.estimates["breakaway"] = Estimate("breakaway", med, med - Z95 * sd, med + Z95 * sd, "N")

    def _release(self, i: int, j: int) -> int | None:
        """The sample where the piston held over [i, j) starts to move, from the raw position.

        The smoothed velocity leaves the hold band about half a window early, and the force
        keeps rising after the release: the raw position, leaving its hold band by four noise
        spreads (and staying out), finds the move, some 5-10 ms late at the rig's 100-400 N/s
        force ramps (the breakaway read +8 % from there). Just after the release the excess
        force grows linearly, F - F_s = r (t - t0), so the piston departs as
        r (t - t0)^3 / (6 m): t0 is the start of the cubic that fits the departure best, up to
        DEPARTURE past the detection. Shorter holds too little of the rise above the noise
        (5 ms read +4 % on issue 14's truth), longer leaves the cubic's range as the chamber
        volumes and the friction move with the piston (45 ms read -5 %; 20 ms +1.1 to +1.6 %).
        """
        x = self.rec.x
        core = x[i:max(i + 1, j - self.n_win)]
        x_hold = float(np.median(core))
        band = max(4.0 * float(np.std(core)), 2e-5)
        N = len(x)
        for k in range(max(i, j - self.n_win), min(N - 5, j + 2 * self.n_win)):
            if np.all(np.abs(x[k:k + 5] - x_hold) > band):
                hi = min(N, k + int(round(DEPARTURE / self.rec.dt)))
                return self._departure(x, x_hold, max(i, k - 2 * self.n_win), hi)
        return None

    @staticmethod
    def _departure(x: np.ndarray, x_hold: float, lo: int, hi: int) -> int:
        """The t0 in [lo, hi) whose one-sided cubic c (t - t0)^3 fits x[lo:hi] - x_hold best."""
        d = x[lo:hi] - x_hold
        d = d * math.copysign(1.0, d[-1])
        n = np.arange(len(d), dtype=float)
        best, best_sse = hi - 1, math.inf
        for t0 in range(len(d) - 5):
            basis = np.maximum(n - t0, 0.0) ** 3
            c = max(float(basis @ d) / float(basis @ basis), 0.0)
            sse = float(np.sum((d - c * basis) ** 2))
            if sse < best_sse:
                best, best_sse = lo + t0, sse
        return best

    # --- chamber flows: valve conductance and regulator -------------------------------

    def _flows(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        rec, kn = self.rec, self.known
        p1, p2 = self.pressures()
        p1s, p2s = (_smooth(p, self.n_win, 0, rec.dt) for p in (p1, p2))
        dp1, dp2 = (_smooth(p, self.n_win, 1, rec.dt) for p in (p1, p2))
        V1, V2 = kn.cylinder.volumes(self.xs)
        kRT = kn.k * kn.R * kn.T0
        m1 = (V1 * dp1 + kn.k * p1s * self.S1 * self.v) / kRT
        m2 = (V2 * dp2 - kn.k * p2s * self.S2 * self.v) / kRT
        return p1s, p2s, m1, m2

    def _unit_flow(self, p_a: np.ndarray, p_b: np.ndarray) -> np.ndarray:
        """ISO 6358 mass flow a -> b for C = 1 m^3/(s Pa)."""
        kn = self.known
        b, rl = kn.valve_b, kn.valve_r_laminar
        zl = (rl - b) / (1.0 - b)
        psi_l = math.sqrt(1.0 - zl * zl)
        one = np.ones_like(p_a)
        m, _ = orifice(p_a, p_b, one, b * one, rl * one, psi_l * one, -psi_l / (1.0 - rl) * one)
        return m

    def _regulator_model(self, tau: float, band: float) -> np.ndarray:
        """p_r [Pa gauge] over each period: the set pressure through the lag and dead band."""
        kn, dt = self.known, self.rec.dt
        g = -math.expm1(-dt / tau)
        out = np.empty(len(self.rec))
        half, y = 0.5 * band, 0.0
        for i, s in enumerate(np.clip(self.rec.p_set, 0.0, kn.p_supply - kn.p_atm).tolist()):
            e = s - y
            if e > half:
                y += (e - half) * g
            elif e < -half:
                y += (e + half) * g
            out[i] = y  # the command of sample i acts over the period after it
        return out

    def _split(self, sel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        fit, val = sel.copy(), sel.copy()
        fit[self.split:] = False
        val[:self.split] = False
        return fit, val

    def regulator(self) -> None:
        """Regulator lag and dead band from the chamber the valve feeds.

        A 5/2 valve sized for the axis drops only tens of Pa at the speeds a servo moves
        (the chamber fills through it far faster than the piston empties it), so the fed
        chamber's pressure is the regulator's output p_r + p_atm to well within the sensor
        noise once the spool has settled: p_r's lag and band are fitted by output error on it.
        """
        rec, r, kn, opt = self.rec, self.result, self.known, self.opt
        p1, p2 = self.pressures()
        p_fed = np.where(rec.valve > 0, p1, p2) - kn.p_atm
        L = kn.cylinder.stroke
        fit, val = self._split((self.since_switch > opt.switch_guard) & (self.xs > opt.end_margin)
                               & (self.xs < L - opt.end_margin))
        if fit.sum() < 200 or val.sum() < 50:
            r.problems.append(f"regulator: only {int(fit.sum() + val.sum())} samples with the valve settled")
            return

        def resid(q: np.ndarray) -> np.ndarray:
            return (self._regulator_model(*np.exp(q)) - p_fed)[fit] * 1e-4

        sol = optimize.least_squares(resid, np.log([0.03, 2000.0]), diff_step=1e-3,
                                     bounds=(np.log([1e-3, 1.0]), np.log([1.0, 1e5])))
        e = sol.fun
        # The chamber lags p_r by its fill time and the residual is correlated over it and
        # the lag: inflate the white covariance by the window length.
        cov = float(e @ e) / max(len(e) - 2, 1) * self.n_win * np.linalg.pinv(sol.jac.T @ sol.jac)
        for i, (name, unit) in enumerate((("regulator_tau", "s"), ("regulator_deadband", "Pa"))):
            q, sd = sol.x[i], math.sqrt(max(cov[i, i], 0.0))
            r.estimates[name] = Estimate(name, math.exp(q), math.exp(q - Z95 * sd), math.exp(q + Z95 * sd), unit)
        model = self._regulator_model(*np.exp(sol.x))
        r.checks["regulator"] = _check("regulator", p_fed[fit], (p_fed - model)[fit], p_fed[val], model[val])
        r.traces.update({"p_fed_measured": p_fed, "p_r_predicted": model})
        self._valve_conductance(model)

    def _valve_conductance(self, p_r: np.ndarray) -> None:
        """C from the feeding chamber's flow, where the valve drops enough pressure to say so."""
        rec, r, kn, opt = self.rec, self.result, self.known, self.opt
        p1s, p2s, m1, m2 = self._flows()
        feed_1 = rec.valve > 0
        p_ch = np.where(feed_1, p1s, p2s)
        m_in = np.where(feed_1, m1, m2)
        noise = float(np.std(np.where(feed_1, self.rec.p1, self.rec.p2) - p_ch))
        drop = kn.p_atm + p_r - p_ch
        need = max(opt.drop_min, 5.0 * noise)
        fit, val = self._split((self.since_switch > opt.switch_guard) & (drop > need))
        if fit.sum() < 100 or val.sum() < 20:
            r.problems.append(
                f"valve_C: not identifiable from this run: the valve dropped more than {need:.0f} Pa "
                f"(5 x the pressure noise) on {int(fit.sum() + val.sum())} samples; the model keeps its value")
            return
        unit = self._unit_flow(kn.p_atm + p_r, p_ch)
        beta, cov, e = hac_ols(unit[fit, None], m_in[fit], 2 * self.n_win)
        r.estimates.update(_estimates(("valve_C",), ("m^3/(s Pa)",), beta, cov))
        r.checks["feed_flow"] = _check("feed_flow", m_in[fit], e, m_in[val], unit[val] * beta[0])

    def run(self) -> Identified:
        self.offsets()
        self.force_balance()
        self.regulator()
        return self.result


def identify_physics(rec: Recording, known: Known, opt: Options | None = None) -> Identified:
    """Every physical parameter the recording supports; see the module docstring."""
    return Identification(rec, known, opt).run()
