"""The commissioning fit report: report.md, report.json and fit.png in the output directory."""

from __future__ import annotations

import datetime
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np

from pneuservo.commission.physics import Identified

PRIOR_KEYS = {"mass": ("cylinder", "mass"), "K_v": ("K_v",), "coulomb": ("coulomb",), "breakaway": ("breakaway",),
              "regulator_tau": ("regulator_tau",), "regulator_deadband": ("regulator_deadband",),
              "valve_C": ("valve_C",)}


def _prior(axis, name: str) -> float | None:
    keys = PRIOR_KEYS.get(name)
    if keys is None:
        return None
    obj = axis
    for k in keys:
        obj = getattr(obj, k)
    return float(obj)


def _commit() -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                             cwd=Path(__file__).parent)
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def _finite(v: float) -> float | None:
    return v if math.isfinite(v) else None


def write(out: Path, source: str, axis, ident: Identified, verdict) -> dict:
    """Write the report files; returns the JSON document."""
    est = {n: {**e.as_dict(), "prior": _prior(axis, n)} for n, e in ident.estimates.items()}
    for e in est.values():
        e["value"] = _finite(e["value"])
        e["ci95"] = [_finite(v) for v in e["ci95"]]
    doc = {
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "commit": _commit(),
        "command": sys.argv,
        "source": source,
        "accepted": verdict.ok,
        "refusals": verdict.refusals,
        "estimates": est,
        "checks": {n: c.as_dict() for n, c in ident.checks.items()},
        "not_identified": ident.problems,
    }
    (out / "report.json").write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n")
    lines = [f"# Commissioning fit report", "", f"Recording: `{source}`. Date {doc['date']}, commit {doc['commit']}.", "",
             "## Verdict", ""]
    if verdict.ok:
        lines.append("The fit is accepted: `axis.yaml` holds the identified axis model.")
    else:
        lines.append("The fit is refused, and no model was written:")
        lines += [f"- {r}" for r in verdict.refusals]
    lines += ["", "## Identified parameters", "",
              "| parameter | identified | 95 % interval | the model believed | unit |", "|---|---|---|---|---|"]
    for n, e in ident.estimates.items():
        prior = _prior(axis, n)
        lines.append(f"| {n} | {e.value:.5g} | [{e.lo:.5g}, {e.hi:.5g}] | {'' if prior is None else f'{prior:.5g}'} | {e.unit} |")
    lines += ["", "## Held-out checks", "", "| model | NRMSE | residual check | samples |", "|---|---|---|---|"]
    for n, c in ident.checks.items():
        lines.append(f"| {n} | {c.nrmse:.4f} | {'pass' if c.residual_ok else 'FAIL'} | {c.samples} |")
    if ident.problems:
        lines += ["", "## Not identified from this run", ""] + [f"- {p}" for p in ident.problems]
    if _plot(out / "fit.png", ident):
        lines += ["", "![measured against predicted](fit.png)"]
    (out / "report.md").write_text("\n".join(lines) + "\n")
    return doc


def _plot(path: Path, ident: Identified) -> bool:
    tr = ident.traces
    if "t" not in tr:
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = tr["t"]
    fig, axes = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    ax = axes[0]
    sel = tr["force_selected"]
    ax.plot(t, tr["a_measured"], lw=0.6, label="x'' measured (smoothed)")
    ax.plot(t, np.where(sel, tr["a_predicted"], np.nan), lw=0.6, label="x'' from the pressures and the fit")
    ax.set_ylabel("acceleration [m/s^2]")
    ax.legend(loc="upper right", fontsize=8)
    ax = axes[1]
    if "p_fed_measured" in tr:
        ax.plot(t, tr["p_fed_measured"] * 1e-5, lw=0.6, label="fed chamber, measured")
        ax.plot(t, tr["p_r_predicted"] * 1e-5, lw=0.6, label="regulator model")
    ax.set_ylabel("pressure [bar gauge]")
    ax.set_xlabel("t [s]")
    ax.legend(loc="upper right", fontsize=8)
    fig.suptitle("Commissioning fit: measured against predicted")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def write_gains(out: Path, doc: dict, tuned) -> None:
    """Add the gains tuned on the identified model (commission.gains.Tuned) to both reports."""
    rows = [("configured", tuned.configured)] + ([("tuned", tuned.best)] if tuned.improved else [])
    doc["gains"] = {"candidates": tuned.candidates, "seeds": {k: list(v) for k, v in tuned.seeds.items()},
                    "chosen": tuned.best.gains,
                    **{name: {"gains": c.gains, "failed": c.failed, "score": _finite(c.score),
                              "figures": {k: _finite(v) for k, v in c.figures.items()}, "faults": list(c.faults)}
                       for name, c in rows}}
    (out / "report.json").write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n")
    lines = ["", "## Gains", "",
             f"MDSC's k1, k2, k3 in `controller.yaml`, picked on the identified model as the truth (estimated states, "
             "noise seeds " + "; ".join(f"{case} {', '.join(map(str, s))}" for case, s in tuned.seeds.items())
             + f") from {tuned.candidates} candidates: the fewest runs that break a floor, then the lowest worst floor "
             "ratio, the largest value/bound of the overshoot and the sine's RMS at their worst and the settled error "
             "at its RMS over the seeds (stick-slip makes it chaotic in the run).", "",
             "| gains | k1 [1/s] | k2 [1/s] | k3 [1/s] | step overshoot, worst [%] | step steady-state error, "
             "RMS [mm] | sine RMS, worst [mm] | runs breaking a floor | worst floor ratio |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, c in rows:
        w = c.figures
        lines.append(f"| {name} | {c.gains['k1']:.4g} | {c.gains['k2']:.4g} | {c.gains['k3']:.4g} | "
                     f"{w['overshoot']:.3g} | {w['steady_state_error']:.3g} | {w['rms_error']:.3g} | {c.failed:.0%} | "
                     f"{c.score:.3g} |")
    with open(out / "report.md", "a") as f:
        f.write("\n".join(lines) + "\n")


def write_verdict(out: Path, doc: dict, verdict: dict, cfg) -> None:
    """Add the robustness verdict, and the axis model and gains it was proved with (``cfg``), to
    report.json and report.md."""
    axis, mdsc = cfg.axis, cfg.controller.mdsc
    doc["proved_with"] = {"axis": {n: _prior(axis, n) for n in PRIOR_KEYS},
                          "gains": {k: getattr(mdsc, k) for k in ("k1", "k2", "k3")}}
    doc["robustness"] = verdict
    (out / "report.json").write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n")
    fails = [v["label"] for v in verdict.values() if not v["holds"]]
    lines = ["", "## Robustness verdict", "",
             "MDSC with the gains of `controller.yaml` on the identified model, over noise seeds; worst over the seeds "
             "against the floors (50 mm step overshoot <= 5 %, steady-state error <= 0.1 mm; 1 Hz, 50 mm sine "
             "RMS <= 0.5 mm; no fault).", "",
             "| scenario | step overshoot [%] | step steady-state error [mm] | sine RMS [mm] | faults | holds |",
             "|---|---|---|---|---|---|"]
    for v in verdict.values():
        cells = [("diverged" if r["worst"] is None else f"{r['worst']:.3g}") for r in v["floors"]]
        lines.append(f"| {v['label']} | {' | '.join(cells)} | {', '.join(v['faults']) or '-'} | "
                     f"{'yes' if v['holds'] else '**no**'} |")
    lines += ["", "It would not hold on: " + "; ".join(fails) + "." if fails else
              "It holds on every scenario above."]
    with open(out / "report.md", "a") as f:
        f.write("\n".join(lines) + "\n")
