"""ACCTC with model errors after a push on the base, with and without null-space damping."""

from dataclasses import replace

from oscarm.experiment import Experiment
from oscarm.simulation import simulate

push = Experiment(step=(0.0, 0.0), disturbance="impulse", disturbance_amplitude=20.0, disturbance_time=0.1,
                  model_error={"m2": 1.1, "Kb": 0.95})
for kn in (0.0, 20.0):
    result = simulate(replace(push, null_space_gain=kn))
    s = result.summary()
    print(f"K_n = {kn:4.1f}: base RMS {s['base_rms'] * 1e3:7.2f} mm, tip RMS x {s['x']['rms'] * 1e3:.3f} mm, "
          f"diverged {s['diverged']}")
