"""The paper's experiments (control.md section 6) as scenarios, and the claims checked on them.

Each figure is a set of cases (a trajectory, a disturbance, a model error) played by several
controllers, on both plants and both kinds of feedback. The claims of the control-core issue
are evaluated on the same runs, so the report and the tests say the same thing.
"""

from __future__ import annotations

from dataclasses import dataclass

from pneuservo.sim import Scenario

FW_PAPER = "sine:offset=5,amplitude=5,frequency=2.5"  # Fw = 5 + 5 sin(5 pi t) N
PLANTS = ("linear", "nonlinear")
FEEDBACKS = ("ideal", "estimated")
BASE = ("pid", "dsc", "mdsc")


@dataclass(frozen=True)
class Case:
    """One panel of a figure: what every controller of the figure is asked to do."""

    label: str
    trajectory: str
    duration: float = 1.0
    disturbance: str | None = None
    noise: float | None = None
    overrides: tuple[tuple[str, object], ...] = ()
    eval_from: float | None = None  # RMS window start; None: the second half


@dataclass(frozen=True)
class Figure:
    key: str
    title: str
    cases: tuple[Case, ...]
    controllers: tuple[str, ...] = BASE


FIGURES = (
    Figure("fig3", "Fig. 3: 10 cm sine tracking", (
        Case("sine 1.6 Hz", "sine:amplitude=0.1,frequency=1.6"),
        Case("sine 5 Hz", "sine:amplitude=0.1,frequency=5"),
    )),
    Figure("fig4", "Fig. 4: step and ramp", (
        Case("step 5 cm", "step:height=0.05,time=0", duration=1.5),
        Case("ramp 0.1 m/s", "ramp:slope=0.1,time=0"),
    )),
    Figure("fig5", "Fig. 5: force disturbance Fw = 5 + 5 sin(5 pi t) N", (
        Case("step 5 cm + Fw", "step:height=0.05,time=0", duration=1.5, disturbance=FW_PAPER),
        Case("sine 5 Hz + Fw", "sine:amplitude=0.1,frequency=5", disturbance=FW_PAPER),
    )),
    Figure("fig6", "Fig. 6: noise on the position feedback (0.1 mm RMS)", (
        Case("step 5 cm + noise", "step:height=0.05,time=0", duration=1.5, noise=1e-4),
        Case("sine 1.6 Hz + noise", "sine:amplitude=0.1,frequency=1.6", noise=1e-4),
    )),
    Figure("fig7", "Fig. 7: against the fuzzy fractional-order PID", (
        Case("ramp 0.1 m/s", "ramp:slope=0.1,time=0"),
        Case("sine 2 Hz", "sine:amplitude=0.1,frequency=2"),
    ), controllers=("pid", "dsc", "mdsc", "ffopid")),
    Figure("model", "Model error: the plant's K1 40 % below the model's", (
        Case("sine 5 Hz, K1 -40 %", "sine:amplitude=0.1,frequency=5",
             overrides=(("simulator.linear.mismatch.K1", 0.6),)),
    ), controllers=("dsc", "mdsc")),
    Figure("fig10", "Fig. 10: position step (the rig experiment)", (
        Case("step 50 mm", "step:height=0.05,time=0.1", duration=1.5),
        Case("sine 1 Hz 50 mm", "sine:amplitude=0.05,frequency=1", duration=2.0),
    )),
    Figure("fig11", "Fig. 11: force impulse in steady state", (
        Case("impulse 50 N x 20 ms", "step:height=0.05,time=0.1", duration=2.0,
             disturbance="impulse:magnitude=50,time=1.0,width=0.02", eval_from=1.0),
    ), controllers=("dsc", "mdsc")),
)


@dataclass(frozen=True)
class Job:
    figure: str
    case: Case
    scenario: Scenario


def jobs(figures=FIGURES, plants=PLANTS, feedbacks=FEEDBACKS) -> list[Job]:
    """Every (figure, case, controller, plant, feedback) run of the report."""
    out = []
    for fig in figures:
        for case in fig.cases:
            for plant in plants:
                for feedback in feedbacks:
                    for ctrl in fig.controllers:
                        s = Scenario(controller=ctrl, plant=plant, feedback=feedback, trajectory=case.trajectory,
                                     disturbance=case.disturbance, noise=case.noise, duration=case.duration,
                                     overrides=case.overrides)
                        out.append(Job(fig.key, case, s))
    return out


SEEDS = tuple(range(8))


def seed_jobs(seeds=SEEDS) -> list[Job]:
    """The nonlinear-plant claims again over sensor-noise seeds: stick-slip makes them seed-dependent."""
    fig = next(f for f in FIGURES if f.key == "fig10")
    out = []
    for case in fig.cases:
        for ctrl in ("pid", "mdsc"):
            for seed in seeds:
                s = Scenario(controller=ctrl, plant="nonlinear", feedback="estimated", trajectory=case.trajectory,
                             duration=case.duration, seed=seed)
                out.append(Job(fig.key, case, s))
    return out


FINE_PERIOD = 5e-5  # s: 20 kHz, where the discrete law is within 1 % of the continuous one
DT_CASES = ("sine 1.6 Hz", "sine 5 Hz")


def dt_jobs() -> list[Job]:
    """DSC on the linear plant, ideal feedback, the Fig. 3 sines at 1 kHz and 20 kHz, plain and with
    the ``lead`` delay compensation (control.md section 3: the discretisation check)."""
    fig = next(f for f in FIGURES if f.key == "fig3")
    out = []
    for case in fig.cases:
        for period in (None, FINE_PERIOD):
            for lead in (False, True):
                over = (("controller.dsc.lead", lead),) + ((("loop.period", period),) if period else ())
                s = Scenario(controller="dsc", plant="linear", feedback="ideal", trajectory=case.trajectory,
                             duration=case.duration, overrides=over)
                out.append(Job("dt", case, s))
    return out


def dt_key(job: Job) -> tuple[str, bool, bool]:
    """(case, at 20 kHz, lead) of a dt_jobs() run."""
    over = dict(job.scenario.overrides)
    return job.case.label, "loop.period" in over, bool(over["controller.dsc.lead"])


@dataclass(frozen=True)
class Claim:
    """A claim of the issue: a measured value against a bound (value <= bound, or >= when 'at_least')."""

    text: str
    value: float
    bound: float
    at_least: bool = False

    @property
    def holds(self) -> bool:
        return self.value >= self.bound if self.at_least else self.value <= self.bound


def claims(table: dict[tuple[str, str, str, str, str], dict],
           dt_table: dict[tuple[str, bool, bool], dict] | None = None) -> list[Claim]:
    """The control-core issue's floors, from metrics keyed (figure, case, controller, plant, feedback),
    and the discretisation check from dt_jobs()'s metrics keyed by dt_key()."""

    def m(fig, case, ctrl, plant="linear", fb="ideal"):
        return table[(fig, case, ctrl, plant, fb)]

    out = [
        Claim("linear, DSC, 10 cm sine 1.6 Hz: RMS error [mm] (2nd half-second)",
              m("fig3", "sine 1.6 Hz", "dsc")["rms_error"] * 1e3, 1.0),
        Claim("linear, DSC, 10 cm sine 5 Hz: RMS error [mm]", m("fig3", "sine 5 Hz", "dsc")["rms_error"] * 1e3, 3.0),
        Claim("linear, 5 Hz sine: PID RMS / DSC RMS",
              m("fig3", "sine 5 Hz", "pid")["rms_error"] / m("fig3", "sine 5 Hz", "dsc")["rms_error"], 5.0, True),
        Claim("linear, 5 cm step under Fw: MDSC / DSC steady-state error",
              m("fig5", "step 5 cm + Fw", "mdsc")["steady_state_error"]
              / m("fig5", "step 5 cm + Fw", "dsc")["steady_state_error"], 0.2),
        Claim("linear, K1 40 % low, 5 Hz sine: MDSC RMS / DSC RMS",
              m("model", "sine 5 Hz, K1 -40 %", "mdsc")["rms_error"]
              / m("model", "sine 5 Hz, K1 -40 %", "dsc")["rms_error"], 0.5),
    ]
    step = m("fig10", "step 50 mm", "mdsc", "nonlinear", "estimated")
    sine = m("fig10", "sine 1 Hz 50 mm", "mdsc", "nonlinear", "estimated")
    pid_step = m("fig10", "step 50 mm", "pid", "nonlinear", "estimated")
    pid_sine = m("fig10", "sine 1 Hz 50 mm", "pid", "nonlinear", "estimated")
    out += [
        Claim("nonlinear, estimated, MDSC, 50 mm step: overshoot [%]", step["overshoot"] * 100, 2.0),
        Claim("nonlinear, estimated, MDSC, 50 mm step: 2 % settling time [s]", step["settling_time"], 0.5),
        Claim("nonlinear, estimated, MDSC, 50 mm step: steady-state error [mm]", step["steady_state_error"] * 1e3, 0.1),
        Claim("nonlinear, estimated, MDSC, 1 Hz 50 mm sine: RMS error [mm]", sine["rms_error"] * 1e3, 1.0),
        Claim("nonlinear, estimated, 50 mm step: PID / MDSC steady-state error",
              pid_step["steady_state_error"] / step["steady_state_error"], 1.0, True),
        Claim("nonlinear, estimated, 1 Hz sine: PID / MDSC RMS error",
              pid_sine["rms_error"] / sine["rms_error"], 1.0, True),
    ]
    for label in DT_CASES if dt_table else ():
        ratio = dt_table[(label, False, False)]["rms_error"] / dt_table[(label, True, False)]["rms_error"]
        # Within +-30 %: |ratio - 1| <= 0.3, the claim's one-sided form.
        out.append(Claim(f"linear, DSC, 10 cm {label}: |RMS at 1 kHz / RMS at 20 kHz - 1|", abs(ratio - 1.0), 0.3))
    return out


# --- issue 10's floors: anywhere in the stroke, loads, the valve (nonlinear, estimated, seeds) ---

MOVE_TO = "move:distance={d},vmax=0.2,amax=2,jmax=50"  # from the start at mid stroke (150 mm)
SINE_20 = "sine:amplitude=0.02,frequency=1"
FW_CONST = "const:value=20"
STROKE = (0.05, 0.15, 0.25)  # m, absolute: the points the 20 mm sine runs about


def move_then(target: float, spec: str) -> str:
    """``spec`` run about the absolute position ``target`` [m], after a profiled move there from mid stroke."""
    d = round(target - 0.15, 6)
    return f"{MOVE_TO.format(d=d)} + {spec}" if d else spec


FLOOR_CASES = tuple(
    [(Case(f"20 mm 1 Hz sine about {x * 1e3:.0f} mm", move_then(x, SINE_20), duration=4.0, eval_from=2.0),
      ("dsc", "mdsc")) for x in STROKE]
    + [(Case(f"{name} held {where}", traj, duration=3.0, disturbance=dist), ("dsc", "mdsc"))
       for name, dist in (("20 N", FW_CONST), ("Fw", FW_PAPER))
       for where, traj in (("at the enable position", "const:value=0"),
                           ("100 mm away", MOVE_TO.format(d=0.1)))]
    + [(Case("at rest after a 50 mm step, 10 um noise", "step:height=0.05,time=0.1", duration=3.0,
             noise=1e-5, eval_from=1.5), ("mdsc",)),
       (Case("step 50 mm", "step:height=0.05,time=0.1", duration=1.5), ("mdsc",)),
       (Case("sine 1 Hz 50 mm", "sine:amplitude=0.05,frequency=1", duration=2.0), ("mdsc",))]
    # Sustained: counted from 10 s to 30 s. The 2nd second alone hid D^'s drift, which took 15 s to
    # bring the valve from 2 to 100 switchings a second (docs/control.md 4.6).
    + [(Case(f"{label}, 10-30 s", traj, duration=30.0, eval_from=10.0), ("mdsc",))
       for label, traj in (("sine 1 Hz 50 mm", "sine:amplitude=0.05,frequency=1"),
                           ("20 mm 1 Hz sine about 250 mm", move_then(0.25, SINE_20)))])


def floor_jobs(seeds=SEEDS) -> list[Job]:
    """Every run of issue 10's floors: nonlinear plant, estimated states, over the noise seeds."""
    return [Job("floors", case, Scenario(controller=ctrl, plant="nonlinear", feedback="estimated",
                                         trajectory=case.trajectory, disturbance=case.disturbance,
                                         noise=case.noise, duration=case.duration, seed=seed))
            for case, ctrls in FLOOR_CASES for ctrl in ctrls for seed in seeds]


def floor_claims(runs: dict[tuple[str, str], list[dict]]) -> list[Claim]:
    """The floors from floor_jobs()'s metrics, keyed (case label, controller) -> one per seed."""
    import numpy as np

    def v(label, ctrl, name, scale=1.0):
        return np.array([np.inf if m[name] is None else m[name] for m in runs[(label, ctrl)]]) * scale

    out = []
    labels = [c.label for c, _ in FLOOR_CASES[:len(STROKE)]]
    worst = [v(lb, "mdsc", "rms_error").max() for lb in labels]
    out.append(Claim("anywhere in the stroke, 20 mm 1 Hz sine about 50/150/250 mm after a move there: "
                     "MDSC worst RMS, largest / smallest", max(worst) / min(worst), 1.3))
    for lb, w in zip(labels, worst):
        out.append(Claim(f"{lb}: MDSC worst RMS / DSC best RMS", w / v(lb, "dsc", "rms_error").min(), 1.0))
    for case, _ in FLOOR_CASES[len(STROKE):len(STROKE) + 4]:
        # Against at least 1 um of DSC error (the sensor's resolution): where stiction holds the
        # piston under both laws both errors are 0 and the ratio says nothing.
        ratio = v(case.label, "mdsc", "steady_state_error") / np.maximum(v(case.label, "dsc", "steady_state_error"), 1e-6)
        out.append(Claim(f"load {case.label}: MDSC / max(DSC, 1 um) steady-state error, worst seed", ratio.max(), 0.2))
    rest, step, sine, long_sine, long_end = (c.label for c, _ in FLOOR_CASES[-5:])
    out += [
        Claim(f"valve {rest}: switchings a second, worst seed", v(rest, "mdsc", "switchings_per_s").max(), 1.0),
        Claim(f"valve, {sine}: switchings a second (2nd second), worst seed",
              v(sine, "mdsc", "switchings_per_s").max(), 10.0),
        Claim(f"with these valve settings, {step}: steady-state error [mm], median",
              float(np.median(v(step, "mdsc", "steady_state_error", 1e3))), 0.05),
        Claim(f"with these valve settings, {step}: steady-state error [mm], worst seed",
              v(step, "mdsc", "steady_state_error", 1e3).max(), 0.1),
        Claim(f"with these valve settings, {sine}: RMS error [mm], worst seed",
              v(sine, "mdsc", "rms_error", 1e3).max(), 0.3),
        Claim(f"valve, {long_sine}: switchings a second, worst seed", v(long_sine, "mdsc", "switchings_per_s").max(), 10.0),
        Claim(f"valve, {long_end}: switchings a second, worst seed", v(long_end, "mdsc", "switchings_per_s").max(), 10.0),
        Claim(f"with these valve settings, {long_sine}: RMS error [mm], worst seed",
              v(long_sine, "mdsc", "rms_error", 1e3).max(), 0.3),
    ]
    return out
