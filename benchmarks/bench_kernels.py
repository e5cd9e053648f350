"""The two closed-loop kernels side by side, and the C++ Pinocchio peer, in one run.

For the five models of :mod:`bench_real_arms` (nq = 3 to 9), the continuous-mode exact-CCTC
kernel (the controller in every RK4 stage) is generated and compiled twice, each into a fresh
generated folder: ``kernel = "expanded"`` (the whole step one straight-line program, what every
kernel was before) and ``kernel = "staged"`` (one RK4 stage's work emitted once, called per
stage). Per kernel: the C lines and the compile's wall-clock seconds (two units at once, this
machine's two cores, one sample), the machine instructions of one step (objdump; the staged
step's: its composition and the stage functions it calls, each counted once per call), and the
steps/s of one trajectory (the scalar path, best of 3 runs of 5) and of 1,000 designs on 2
threads (best of 3) for the 2,000 steps of 2 s at dt = 1 ms. Beside them the C++ Pinocchio
peer of :mod:`bench_real_arms` on the same problem (same law, RK4, start state and gains;
checked against our trajectory to 1e-9).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
from bench_closed_loop import machine_instructions
from bench_real_arms import (
    BATCH,
    N_STEPS,
    REPEATS,
    THREADS,
    _best,
    _stiffness_damping,
    cpp_pinocchio,
    generated_root,
    model_table,
    models,
)

KERNELS = ("expanded", "staged")


def _step_instructions(library: Path, kernel: str, lanes: int) -> int | None:
    """Machine instructions one step executes: the staged step's composition plus its calls."""
    own = machine_instructions(library, f"oscarm_loop_soa{lanes}").get("instructions")
    if kernel == "expanded" or own is None:
        return own
    stage = machine_instructions(library, f"osc_stage_rhs{lanes}").get("instructions", 0)
    observe = machine_instructions(library, f"osc_stage_observe{lanes}").get("instructions", 0)
    rk4 = machine_instructions(library, f"osc_rk4_times{lanes}").get("instructions", 0)
    return own + 4 * stage + observe + rk4


def _kernel(params, kernel: str) -> dict:
    from oscarm.experiment import Experiment, Gains
    from oscarm.simulation import Simulator

    started = time.perf_counter()
    sim = Simulator(Experiment(mode="continuous", kernel=kernel), params=params)
    generated = time.perf_counter() - started
    assert sim.loop.structure["kernel"] == kernel
    m = len(sim.description.task_rows)
    rng = np.random.default_rng(0)
    Kp, Kd = rng.uniform(10, 50, (BATCH, m)), rng.uniform(5, 40, (BATCH, m))
    prep = sim.loop._prepare(sim.experiment, sim.p_plant[None, :])
    inputs = dict(prep["inputs"], gains=sim.loop.gain_array(Gains.of(Kp[:1], Kd[:1], 0.0), sim.experiment))
    one = N_STEPS / _best(lambda: sim.loop._call(prep["s0"], inputs, sim.experiment, False, 1, "scalar", False),
                          number=5, repeat=REPEATS)
    designs = Gains.of(Kp, Kd, 0.0)
    if sim.run(designs, store_trajectories=False, nthreads=THREADS).metrics["diverged"].any():
        raise SystemExit(f"{sim.description.params.name}: a design diverged; the steps/s would count steps not taken")
    batch = BATCH * N_STEPS / _best(lambda: sim.run(designs, store_trajectories=False, nthreads=THREADS), repeat=REPEATS)
    library = sim.loop.folder / "liboscarm_model.so"
    return {"sim": sim, "Kp": Kp, "Kd": Kd, "prep": prep,
            "lines": (sim.loop.folder / "oscarm_model.c").read_text().count("\n"),
            "compile_s": sim.loop.manifest["build"]["seconds"], "generate_s": generated,
            "instructions": {lanes: _step_instructions(library, kernel, lanes) for lanes in (1, 8)},
            "one_steps_per_s": one, "batch_steps_per_s": batch}


def run() -> dict:
    from oscarm.experiment import Gains
    from oscarm.machine import cpu_ghz

    results = {}
    with tempfile.TemporaryDirectory() as tmp, generated_root() as set_root:
        folder = Path(tmp) / "models"
        folder.mkdir()
        for i, (label, params) in enumerate(models(folder)):
            row = {}
            for kernel in KERNELS:
                set_root(Path(tmp) / f"{i}-{kernel}")
                row[kernel] = _kernel(params, kernel)
            staged = row["staged"]
            sim, prep = staged["sim"], staged["prep"]
            first = sim.run(Gains.of(staged["Kp"][:1], staged["Kd"][:1], 0.0))
            s0 = prep["s0"][0]
            Hd = prep["H0"][0] + prep["inputs"]["ref"][sim.loop.layouts["ref"].slices()["step"]]
            K, D = _stiffness_damping(sim.description)
            cpp = cpp_pinocchio(sim.description, s0, Hd, K, D, staged["Kp"], staged["Kd"], first.q[0])
            expanded_first = row["expanded"]["sim"].run(Gains.of(staged["Kp"][:1], staged["Kd"][:1], 0.0))
            entry = {kernel: {k: v for k, v in r.items() if k not in ("sim", "Kp", "Kd", "prep")}
                     for kernel, r in row.items()}
            entry.update(nq=sim.description.nq, clock_GHz=cpu_ghz(), cpp_one_steps_per_s=N_STEPS / cpp["one_trajectory_s"],
                         cpp_batch_steps_per_s=BATCH * N_STEPS / cpp["batch_s"],
                         kernels_max_abs_difference=float(np.abs(first.q - expanded_first.q).max()))
            results[label] = entry
    return results


def markdown(r: dict) -> str:
    head, rule, row = model_table(r, lambda e: e["nq"])

    def bound(e, kernel):
        """Steps/s one core can do at most: the clock times 4 instructions a cycle over the step's."""
        return e["clock_GHz"] * 1e9 * 4 / e[kernel]["instructions"][1]

    def ratio(e, key):
        return e["staged"][key] / e["expanded"][key]

    lines = [head, rule,
             row("C lines, expanded / staged",
                 lambda e: f"{e['expanded']['lines'] / 1e3:.1f}k / {e['staged']['lines'] / 1e3:.1f}k"),
             row("compile, expanded / staged, s",
                 lambda e: f"{e['expanded']['compile_s']:.1f} / {e['staged']['compile_s']:.1f}"),
             row("generate (derive, emit, compile), expanded / staged, s",
                 lambda e: f"{e['expanded']['generate_s']:.1f} / {e['staged']['generate_s']:.1f}"),
             row("step machine instructions, 1 lane, expanded / staged",
                 lambda e: f"{e['expanded']['instructions'][1]:,} / {e['staged']['instructions'][1]:,}"),
             row("one-lane bound at 4 instructions a cycle, expanded / staged, steps/s",
                 lambda e: " / ".join(f"{bound(e, k) / 1e3:.0f} k" for k in KERNELS)),
             row("one trajectory, expanded, steps/s (of its bound)",
                 lambda e: f"{e['expanded']['one_steps_per_s'] / 1e3:.0f} k "
                           f"({e['expanded']['one_steps_per_s'] / bound(e, 'expanded'):.0%})"),
             row("one trajectory, staged, steps/s (staged / expanded; of its bound)",
                 lambda e: f"{e['staged']['one_steps_per_s'] / 1e3:.0f} k ({ratio(e, 'one_steps_per_s'):.2f}; "
                           f"{e['staged']['one_steps_per_s'] / bound(e, 'staged'):.0%})"),
             row("one trajectory, C++ Pinocchio, steps/s (staged / peer)",
                 lambda e: f"{e['cpp_one_steps_per_s'] / 1e3:.0f} k "
                           f"({e['staged']['one_steps_per_s'] / e['cpp_one_steps_per_s']:.1f}x)"),
             row(f"{BATCH:,} designs, {THREADS} threads, expanded, steps/s",
                 lambda e: f"{e['expanded']['batch_steps_per_s'] / 1e6:.2f} M"),
             row(f"{BATCH:,} designs, {THREADS} threads, staged, steps/s (staged / expanded)",
                 lambda e: f"{e['staged']['batch_steps_per_s'] / 1e6:.2f} M ({ratio(e, 'batch_steps_per_s'):.2f})"),
             row(f"{BATCH:,} designs, C++ Pinocchio, {THREADS} threads, steps/s (staged / peer)",
                 lambda e: f"{e['cpp_batch_steps_per_s'] / 1e6:.3f} M "
                           f"({e['staged']['batch_steps_per_s'] / e['cpp_batch_steps_per_s']:.1f}x)"),
             row("largest q difference, staged against expanded", lambda e: f"{e['kernels_max_abs_difference']:.1e}")]
    return "\n".join(lines)
