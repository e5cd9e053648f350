"""The scripts in examples/ run as a user would run them, and say what they should."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def run(name: str) -> str:
    proc = subprocess.run([sys.executable, str(EXAMPLES / name)], capture_output=True, text=True,
                          env=dict(os.environ), timeout=300)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


def test_compiled_dynamics_example():
    assert "compiled dynamics agree with Pinocchio" in run("compiled_dynamics.py")


def test_gain_sweep_example_ranks_like_the_paper():
    out = run("gain_sweep.py")
    assert "rank: Kd > Kp > Ki" in out


def test_null_space_example_damps_the_base():
    out = run("acctc_null_space.py")
    rms = [float(x) for x in re.findall(r"base RMS\s+([0-9.]+) mm", out)]
    assert len(rms) == 2 and rms[1] < 0.7 * rms[0]  # 18 mm -> 10 mm with these model errors


def test_kernel_folder_example_runs_a_copied_kernel_like_the_simulator():
    out = run("kernel_folder.py")
    assert "identical to the Simulator: True" in out
    rms = [float(x) for x in re.search(r"base RMS per design \[mm\]: \[([^\]]*)\]", out).group(1).split()]
    assert len(rms) == 3 and all(r > 0 for r in rms)
