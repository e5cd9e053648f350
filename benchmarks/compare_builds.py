"""Two builds of oscarm side by side: the closed loop and the dynamics batch, alternating.

Usage: ``python benchmarks/compare_builds.py OLD_PYTHON NEW_PYTHON [--rounds 3] [--real-arms]``

Each PYTHON is the interpreter of a virtual environment with one build of oscarm installed (a
worktree of an older commit, say). Every round runs the same workload once in each, one fresh
process per build, so host load falls on both alike; each process reports the best of several
repeats. This is how a change to the code generator is checked against the build before it
(see BENCHMARKS.md); ``benchmarks/run.py`` measures one build against the peers.
``--real-arms`` runs, instead of the 2R's workload, the closed loop of each model of
``bench_real_arms`` (continuous mode, the kernel "auto" builds: one trajectory on the scalar
path and 1,000 designs on 2 threads, 2,000 steps each) and reports each build's kernel
generation time too.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

WORKLOAD = r'''
import json, os, timeit
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_WAIT_POLICY", "passive")
import numpy as np
import oscarm
try:
    from oscarm.experiment import Experiment, Gains
    from oscarm.simulation import Simulator
    NEW = True
except ImportError:  # builds before the closed-loop stage issue
    from oscarm.runtime.experiment import Experiment, Gains
    from oscarm.runtime.simulation import Simulator
    NEW = False

N, DT = 2000, 1e-3


def best(fn, number=1, repeat=7):
    return min(timeit.repeat(fn, number=number, repeat=repeat)) / number


out = {}
rng = np.random.default_rng(0)
designs = Gains.of(rng.uniform(10, 50, (1000, 2)), rng.uniform(5, 40, (1000, 2)), 0.0)
one = Gains.of(40.0, 10.0, 0.0)
for mode in ("continuous", "sampled"):
    sim = Simulator(Experiment(mode=mode))
    p = sim.description.params.vector()[None, :]
    if NEW:
        prep = sim.loop._prepare(sim.experiment, p)
        inputs = dict(prep["inputs"], gains=sim.loop.gain_array(one, sim.experiment))
        call = lambda path: sim.loop._call(prep["s0"], inputs, sim.experiment, False, 1, path, False)
    else:
        prep = sim._prepare(p)
        inputs = dict(prep["inputs"], gains=sim.gain_array(one))
        call = lambda path: sim.kernel.run(prep["s0"], inputs, N, DT, False, 1, path)
    for path in ("scalar", "fast"):
        out[f"{mode}, one trajectory, {path} path [M steps/s]"] = N / best(lambda: call(path), number=20) / 1e6
    sim.run(designs, store_trajectories=False, nthreads=2)
    seconds = best(lambda: sim.run(designs, store_trajectories=False, nthreads=2))
    out[f"{mode}, batch of 1,000, 2 threads [M steps/s]"] = 1000 * N / seconds / 1e6
model = oscarm.compile_model()
Q, V = rng.uniform(-1, 1, (100_000, 3)), rng.uniform(-1, 1, (100_000, 3))
outs = [np.empty((100_000, r * c)) for _, (r, c) in model.signatures["terms"].outputs]
for threads in (1, 2):
    seconds = best(lambda: model.batch("terms", Q, V, out=outs, nthreads=threads), number=3)
    out[f"dynamics terms, batch of 1e5, fast path, {threads} thread(s) [ns/state]"] = seconds / 1e5 * 1e9
print(json.dumps(out))
'''


REAL_ARMS = r'''
import json, os, sys, time, timeit
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_WAIT_POLICY", "passive")
import numpy as np
from oscarm.experiment import Experiment, Gains
from oscarm.simulation import Simulator

N = 2000


def best(fn, number=1, repeat=3):
    return min(timeit.repeat(fn, number=number, repeat=repeat)) / number


out = {}
for label, params in json.loads(sys.argv[1]):
    started = time.perf_counter()
    sim = Simulator(Experiment(mode="continuous"), params=params or None)
    out[f"{label}: kernel generated and built [s]"] = time.perf_counter() - started
    m = len(sim.description.task_rows)
    rng = np.random.default_rng(0)
    Kp, Kd = rng.uniform(10, 50, (1000, m)), rng.uniform(5, 40, (1000, m))
    prep = sim.loop._prepare(sim.experiment, sim.p_plant[None, :])
    inputs = dict(prep["inputs"], gains=sim.loop.gain_array(Gains.of(Kp[:1], Kd[:1], 0.0), sim.experiment))
    call = lambda: sim.loop._call(prep["s0"], inputs, sim.experiment, False, 1, "scalar", False)
    out[f"{label}: one trajectory [k steps/s]"] = N / best(call, number=5) / 1e3
    designs = Gains.of(Kp, Kd, 0.0)
    sim.run(designs, store_trajectories=False, nthreads=2)
    seconds = best(lambda: sim.run(designs, store_trajectories=False, nthreads=2))
    out[f"{label}: 1,000 designs, 2 threads [M steps/s]"] = 1000 * N / seconds / 1e6
print(json.dumps(out))
'''


def _real_arm_models(folder: str) -> str:
    """The models of bench_real_arms as JSON [label, parameter file or ""]: the Panda arm's file
    is written into ``folder`` once, by this build, and read by both."""
    from pathlib import Path

    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from bench_real_arms import models

    return json.dumps([[label, str(params) if params else ""] for label, params in models(Path(folder))])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("old", help="the Python of the build measured against")
    parser.add_argument("new", help="the Python of the build under test")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--real-arms", action="store_true", help="the real arms' closed loops instead of the 2R's")
    args = parser.parse_args()
    runs: dict[str, list[dict]] = {"old": [], "new": []}
    with tempfile.TemporaryDirectory() as tmp:
        command = ["-c", REAL_ARMS, _real_arm_models(tmp)] if args.real_arms else ["-c", WORKLOAD]
        for k in range(args.rounds):
            for name in ("old", "new"):
                # Each build generates into a folder of its own: their hashes may collide. A
                # fresh one each round, so every round's generation time is a build from nothing.
                env = dict(os.environ, OSCARM_GENERATED_DIR=os.path.join(tmp, f"{name}{k}"))
                proc = subprocess.run([getattr(args, name), *command], capture_output=True, text=True, env=env,
                                      check=True)
                runs[name].append(json.loads(proc.stdout.strip().splitlines()[-1]))
    print("| workload | old build | new build | new over old (best; > 1: the new build is faster) |\n|---|---|---|---:|")
    for key in runs["old"][0]:
        old, new = [r[key] for r in runs["old"]], [r[key] for r in runs["new"]]
        lower = "ns/state" in key or "[s]" in key  # a time: less is better
        best = min if lower else max
        ratio = best(old) / best(new) if lower else best(new) / best(old)
        print(f"| {key} | {', '.join(f'{x:.3g}' for x in old)} | {', '.join(f'{x:.3g}' for x in new)} | {ratio:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
