"""A closed-loop kernel generated here, copied away, and run on its own (numpy only).

This is what a cluster worker or a target computer does: it receives the folder, loads it
with oscarm.runtime (which imports neither CasADi nor Pinocchio and needs no compiler), and
runs any experiment of the kernel's structure with its own numeric settings.
"""

import shutil
import tempfile
from pathlib import Path

import numpy as np

import oscarm
from oscarm.experiment import Experiment, Gains
from oscarm.runtime import load_closed_loop
from oscarm.simulation import Simulator
from oscarm.urdf import load_description

push = Experiment(mode="continuous", disturbance="impulse", disturbance_amplitude=20.0, null_space_gain=20.0)
built = oscarm.generate_closed_loop(load_description(), push)   # generate + build (or reuse)
print("kernel:", built.folder.name, "(cache hit)" if built.cache_hit else "(built)")

with tempfile.TemporaryDirectory() as elsewhere:
    copy = Path(elsewhere) / built.folder.name
    shutil.copytree(built.folder, copy)
    loop = load_closed_loop(copy)
    print("structure:", dict(loop.structure))
    gains = Gains.of(np.array([[20.0], [40.0], [80.0]]), 10.0, 0.0)  # three designs (rows) in one call
    longer = Experiment(mode="continuous", disturbance="impulse", disturbance_amplitude=20.0,
                        null_space_gain=20.0, horizon=3.0)           # same structure, other numbers
    alone = loop.run(gains, longer)
    print("base RMS per design [mm]:", np.round(alone.metrics["base_rms"] * 1e3, 3))

# The building layer's Simulator returns the same numbers, bit for bit.
same = Simulator(longer).run(gains)
assert np.array_equal(same.metrics["base_rms"], alone.metrics["base_rms"])
assert np.array_equal(same.H, alone.H)
print("identical to the Simulator:", True)
