"""The extended study (oscarm.ship_deck): a Panda from example-robot-data on a passive
heave-pitch-roll deck holds a 6-D tool pose under a seeded sea.

References: the deck's own motion (the pose error must be a small fraction of what the sea does
to the deck), and the experiment's definition (a sea, told to the controller, on a passive base).
The example (--quick: one case) builds an 11-coordinate kernel (about 90 s here) unless
tests/test_reproduce.py's quick extended report has built it; `reproduce --extended` is tested
there. The case with base damping (a second kernel) runs in the full study only.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from oscarm.ship_deck import FIGURES

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "ship_deck.py"


@pytest.mark.slow
def test_the_example_holds_the_pose_while_the_sea_moves_the_deck(tmp_path):
    proc = subprocess.run([sys.executable, str(EXAMPLE), str(tmp_path / "figures"), "2", "--quick"], capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    lines = [line for line in proc.stdout.splitlines() if "max position error" in line]
    assert len(lines) == 1, proc.stdout  # --quick: the case without base damping
    for line in lines:
        position = float(re.search(r"max position error ([0-9.]+) um", line).group(1)) * 1e-6
        orientation = float(re.search(r"max orientation error ([0-9.]+) mrad", line).group(1)) * 1e-3
        heave = float(re.search(r"heave ([0-9.]+)", line).group(1)) * 1e-3
        assert heave > 1e-3  # the sea moves the deck by millimetres ...
        assert position < 0.01 * heave and orientation < 1e-3  # ... the tool by a hundredth of that
    assert sorted(p.name for p in (tmp_path / "figures").iterdir()) == sorted(FIGURES)
