"""Tuning speed: the Table 1 sweep end to end and a 20 x 20 x 20 gain grid (see BENCHMARKS.md).

Both after code generation (cache hits), in process, against the same work done by numeric
Pinocchio in a Python RK4 loop (its steps/s measured in bench_closed_loop on a subset and
extrapolated to the designs x 2,000 steps).
"""

from __future__ import annotations

import timeit

import numpy as np


def run(pinocchio_steps_per_s: float) -> dict:
    from oscarm.experiment import Experiment
    from oscarm.simulation import Simulator
    from oscarm.tuning.search import grid_sweep
    from oscarm.tuning.sweeps import sweep

    sim = Simulator(Experiment())
    sweep("x", simulator=sim)
    table_s = min(timeit.repeat(lambda: sweep("x", simulator=sim), number=5, repeat=5)) / 5
    values = np.geomspace(1, 200, 20)
    ki = np.geomspace(0.1, 100, 20)
    grid_sweep(values, values, ki, simulator=sim)
    grid_s = min(timeit.repeat(lambda: grid_sweep(values, values, ki, simulator=sim), number=1, repeat=3))
    steps = Experiment().n_samples
    return {"table1_s": table_s, "grid_s": grid_s, "grid_designs": 8000,
            "table1_pinocchio_s": 12 * steps / pinocchio_steps_per_s,
            "grid_pinocchio_s": 8000 * steps / pinocchio_steps_per_s}


def markdown(r: dict) -> str:
    return "\n".join([
        "| task | oscarm | Pinocchio Python RK4 (extrapolated) | ratio |",
        "|---|---:|---:|---:|",
        f"| Table 1 sweep: 12 designs simulated and graded | {r['table1_s'] * 1e3:.1f} ms | {r['table1_pinocchio_s']:.1f} s | "
        f"{r['table1_pinocchio_s'] / r['table1_s']:,.0f}x |",
        f"| 20 x 20 x 20 grid: 8,000 designs (Eq. 22 violations skipped) | {r['grid_s']:.2f} s | "
        f"{r['grid_pinocchio_s'] / 3600:.1f} h | {r['grid_pinocchio_s'] / r['grid_s']:,.0f}x |",
    ])
