"""Draw a telemetry recording: position and reference, error, command and voltage, pressures, timing.

FILE is a recording written by the daemon (``run.npy``, with its ``run.NNNN.npy`` segments) or
a directory of them. Positions are the rig's absolute positions; the timing panel shows the
worst value per plotted point, so a single late cycle stays visible in a long recording.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from pneuservo.cli.main import finite, output_file
from pneuservo.daemon import telemetry
from pneuservo.errors import CommandError

MAX_POINTS = 20_000  # per line: more is invisible at screen resolution and slow to draw


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", metavar="FILE", help="recording (.npy) or directory of recordings")
    p.add_argument("--out", metavar="PNG", help="image to write (default: FILE with .png)")
    p.add_argument("--start", type=finite, metavar="S", help="from this recorded time [s]")
    p.add_argument("--end", type=finite, metavar="S", help="up to this recorded time [s]")
    p.add_argument("--title", help="figure title (default: the file name)")


def select(d: np.ndarray, start: float | None, end: float | None) -> np.ndarray:
    keep = np.ones(d.size, bool)
    if start is not None:
        keep &= d["t"] >= start
    if end is not None:
        keep &= d["t"] <= end
    return d[keep]


def bucket_max(a: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(index of each bucket's first sample, the bucket's maximum), at most n buckets."""
    step = max(1, -(-a.size // n))
    idx = np.arange(0, a.size, step)
    return idx, np.maximum.reduceat(a, idx)


def draw(d: np.ndarray, out: str | Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    step = max(1, -(-d.size // MAX_POINTS))
    s = d[::step]
    t = s["t"]
    fig, ax = plt.subplots(6, 1, sharex=True, figsize=(9, 11),
                           gridspec_kw={"height_ratios": [3, 2, 2, 2, 2, 1]})
    ax[0].plot(t, s["x_ref"] * 1e3, "k--", lw=1, label="reference")
    ax[0].plot(t, s["x"] * 1e3, lw=1, label="measured x")
    ax[0].plot(t, s["x1"] * 1e3, lw=0.8, alpha=0.7, label="estimate x1")
    ax[0].set_ylabel("position [mm]")
    ax[0].legend(loc="best", fontsize=8)
    ax[1].plot(t, (s["x_ref"] - s["x"]) * 1e3, lw=1)
    ax[1].set_ylabel("error [mm]")
    ax[2].plot(t, s["u"] / 1e5, lw=1, label="u")
    ax[2].set_ylabel("u [bar]")
    volt = ax[2].twinx()
    volt.plot(t, s["voltage"], "C1", lw=0.8, alpha=0.7)
    volt.set_ylabel("regulator [V]", color="C1")
    ax[3].plot(t, s["p1"] / 1e5, lw=1, label="p1")
    ax[3].plot(t, s["p2"] / 1e5, lw=1, label="p2")
    ax[3].set_ylabel("pressure [bar abs]")
    ax[3].legend(loc="best", fontsize=8)
    for name in ("wake_latency", "t_read", "t_control", "t_write"):
        idx, worst = bucket_max(d[name], MAX_POINTS)
        ax[4].plot(d["t"][idx], worst * 1e6, lw=0.8, label=name)
    late = np.flatnonzero(np.diff(d["overruns"]) > 0) + 1
    if late.size:
        ax[4].plot(d["t"][late], np.zeros(late.size), "rv", ms=4, label=f"overrun ({late.size})")
    ax[4].set_ylabel("cycle [µs]")
    ax[4].legend(loc="upper right", fontsize=7, ncol=3)
    ax[5].step(t, s["state"], where="post", lw=1, label="state")
    code = ax[5].twinx()
    code.step(t, s["fault"], "r", where="post", lw=1)
    code.set_ylim(-0.5, max(1.0, float(np.nanmax(s["fault"]))) + 0.5)  # 0 (no fault) at the bottom
    code.set_ylabel("fault", color="r")
    from pneuservo.daemon.drive import DriveState

    names = [state.value for state in DriveState]  # the loop records the state as its index here
    ax[5].set_yticks(range(len(names)), names, fontsize=7)
    ax[5].set_ylim(-0.5, len(names) - 0.5)
    ax[5].set_ylabel("state")
    ax[5].set_xlabel("t [s]")
    for a in ax:
        a.grid(True, alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)


def main(args: argparse.Namespace) -> int:
    try:
        d = telemetry.load(args.file)
    except telemetry.TelemetryError as exc:  # names the file, what it is and what was expected
        raise CommandError(str(exc)) from None
    except (OSError, ValueError) as exc:
        raise CommandError(f"{args.file}: cannot read the recording: {getattr(exc, 'strerror', None) or exc}") from None
    d = select(d, args.start, args.end)
    if d.size == 0:
        raise CommandError(f"{args.file}: no records in the selected time range")
    path = Path(args.file)
    out = output_file(args.out if args.out else (path / "recording.png" if path.is_dir() else path.with_suffix(".png")),
                      "--out")
    draw(d, out, args.title or path.name)
    lost = int(np.sum(np.maximum(np.diff(d["seq"]) - 1, 0)))  # gaps in seq: records the ring overwrote
    print(f"{out}: {d.size} records, t {d['t'][0]:.3f}..{d['t'][-1]:.3f} s, {lost} lost")
    return 0
