"""benchmarks/daemon_valve.py in a short form, so that the harness behind docs/control.md 4.7's
daemon figures cannot rot: two `pneuservo run` on the simulated rig at once, driven through
`pneuservo ctl`, each recording read back into its row (no assertion on the valve's count: 4 s
say nothing of a ring that takes a minute)."""

from __future__ import annotations

import re
import subprocess
import sys

import pytest

from conftest import REPO


@pytest.mark.slow
def test_both_daemons_track_the_sine_and_fill_their_rows(tmp_path):
    out = tmp_path / "daemon_valve.md"
    proc = subprocess.run([sys.executable, "-m", "benchmarks.daemon_valve", "--duration", "4", "--window", "2",
                           "--out", str(out)], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = [line for line in out.read_text().splitlines() if line.startswith(("| base", "| shipped"))]
    assert [r.split(" | ")[0] for r in rows] == ["| base (controller.mdsc.beta_speed=0)", "| shipped"], rows
    for row in rows:
        cells = row.strip("|").split(" | ")[1:]
        assert len(cells) == 3, row  # two 2 s windows and the whole run
        for cell in cells:
            sw, rms, beta, D = (float(v) for v in re.findall(r"[-+\d.e]+|nan", cell))
            assert sw >= 0 and 0 < rms < 2.0 and 0.25 * 12.3 < beta < 4 * 12.3 and 0 <= D <= 1500, row
