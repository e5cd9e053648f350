"""Speed of the compiled dynamics against Pinocchio numeric from Python, in one run.

Measures (see BENCHMARKS.md for the results and the machine):

1. one call of all terms for one state: oscarm's lean and safe styles, Pinocchio's algorithms
   for the same terms, the issue's reference subset (crba + rnea + Jacobian + its time
   variation), and the same casadi Function in CasADi's virtual machine;
2. a batch of 10^5 states (K and D left out, buffers reused) on 1 and 2 threads, against
   Pinocchio per state from a Python loop (timed on a subset and extrapolated);
3. regeneration after a parameter change (the C++ bridge already built);
4. the one-time C++ build of the bridge: wall time and peak memory (skip with --skip-build).

Run: ``.venv/bin/python benchmarks/run.py`` (or ``make bench``).
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import tempfile
import time
import timeit
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def pinocchio_all_terms(pin, model, data, tip, q, v):
    """The same terms as oscarm's `terms`, from numeric Pinocchio."""
    lwa = pin.LOCAL_WORLD_ALIGNED
    pin.crba(model, data, q)
    pin.nonLinearEffects(model, data, q, v)
    pin.computeGeneralizedGravity(model, data, q)
    pin.computeCoriolisMatrix(model, data, q, v)
    pin.computeJointJacobians(model, data, q)
    pin.updateFramePlacements(model, data)
    pin.getFrameJacobian(model, data, tip, lwa)
    pin.computeJointJacobiansTimeVariation(model, data, q, v)
    pin.getFrameJacobianTimeVariation(model, data, tip, lwa)


def best_per_call(fn, number: int, repeat: int = 5) -> float:
    """Seconds per call, best of `repeat` runs of `number` calls."""
    return min(timeit.repeat(fn, number=number, repeat=repeat)) / number


def single_state(model) -> dict:
    import casadi as ca
    import pinocchio as pin

    from oscarm.urdf import frame_index, load_description

    description = load_description()
    pmodel = description.pinocchio_model()
    data = pmodel.createData()
    tip = frame_index(pmodel, description.params.tip_frame)
    q = np.array([0.01, np.pi / 4, np.pi / 2])
    v = np.array([0.1, 0.5, -0.5])
    a = np.zeros(3)
    lwa = pin.LOCAL_WORLD_ALIGNED

    def pinocchio_all():
        pinocchio_all_terms(pin, pmodel, data, tip, q, v)

    def pinocchio_subset():
        pin.crba(pmodel, data, q)
        pin.rnea(pmodel, data, q, v, a)
        pin.computeJointJacobians(pmodel, data, q)
        pin.getFrameJacobian(pmodel, data, tip, lwa)
        pin.computeJointJacobiansTimeVariation(pmodel, data, q, v)
        pin.getFrameJacobianTimeVariation(pmodel, data, tip, lwa)

    ws = model.workspace("terms")
    functions = json.loads((model.folder / "functions.json").read_text())
    vm = ca.Function.deserialize(functions["terms"])
    n = 20000
    times = {
        "oscarm lean (Workspace)": best_per_call(lambda: ws(q, v), n),
        "oscarm safe (model.terms)": best_per_call(lambda: model.terms(q, v), n),
        "Pinocchio, same terms": best_per_call(pinocchio_all, n),
        "Pinocchio, crba + rnea + J + Jdot": best_per_call(pinocchio_subset, n),
        "CasADi virtual machine (terms)": best_per_call(lambda: vm(q, v), n // 10),
    }
    return {k: t * 1e6 for k, t in times.items()}


def batch(model, n: int = 100_000) -> dict:
    import pinocchio as pin

    from oscarm.urdf import frame_index, load_description

    rng = np.random.default_rng(1)
    q = rng.uniform(-np.pi, np.pi, (n, 3))
    q[:, 0] = rng.uniform(-0.1, 0.1, n)
    v = rng.uniform(-5, 5, (n, 3))
    sig = model.signatures["terms"]
    outs = [np.empty((n, r * c)) for _, (r, c) in sig.outputs]
    out_doubles = sum(r * c for _, (r, c) in sig.outputs)
    result = {"states": n, "bytes_per_state": 8 * (6 + out_doubles)}
    for path in ("fast", "reference"):
        for threads in (1, 2):
            model.batch("terms", q, v, out=outs, nthreads=threads, path=path)
            seconds = min(timeit.repeat(lambda: model.batch("terms", q, v, out=outs, nthreads=threads, path=path),
                                        number=1, repeat=7))
            result[f"{path}_ns_per_state_{threads}t"] = seconds / n * 1e9
            result[f"{path}_bandwidth_GBps_{threads}t"] = result["bytes_per_state"] * n / seconds / 1e9

    description = load_description()
    pmodel = description.pinocchio_model()
    data = pmodel.createData()
    tip = frame_index(pmodel, description.params.tip_frame)
    subset = 2000

    def loop():
        for i in range(subset):
            pinocchio_all_terms(pin, pmodel, data, tip, q[i], v[i])

    seconds = min(timeit.repeat(loop, number=1, repeat=3))
    result["pinocchio_ns_per_state"] = seconds / subset * 1e9
    result["pinocchio_subset"] = subset
    return result


def regeneration() -> dict:
    from oscarm.generation import generate
    from oscarm.urdf import load_description

    times = []
    with tempfile.TemporaryDirectory() as root:
        generate(load_description(), root=root)  # warm imports
        for k in range(3):
            t0 = time.perf_counter()
            description = load_description(None, {"m1": 0.5 + 0.01 * (k + 1)})
            t1 = time.perf_counter()
            built = generate(description, root=root)
            t2 = time.perf_counter()
            assert not built.cache_hit
            times.append((t1 - t0, t2 - t1, t2 - t0))
    best = min(times, key=lambda t: t[2])
    return {"describe_s": best[0], "derive_codegen_compile_s": best[1], "total_s": best[2]}


def cxx_build() -> dict:
    """Build the wheel from scratch in a fresh build folder (no build isolation)."""
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation",
               f"-Cbuild-dir={tmp}/build", "-w", f"{tmp}/wheel", str(REPO)]
        t0 = time.perf_counter()
        before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
        subprocess.run(cmd, check=True)
        seconds = time.perf_counter() - t0
        peak_kib = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return {"wall_s": seconds, "peak_rss_GiB": max(peak_kib, before) / 2**20}


def machine() -> dict:
    import casadi
    import pinocchio

    from oscarm.machine import cpu_name

    cpu = cpu_name()
    cc = subprocess.run([os.environ.get("CC", "cc"), "--version"], capture_output=True, text=True).stdout.splitlines()[0]
    return {"cpu": cpu, "cores": os.cpu_count(), "python": sys.version.split()[0], "numpy": np.__version__,
            "casadi": casadi.__version__, "pinocchio": pinocchio.__version__, "cc": cc}


def run(skip_build: bool = False) -> dict:
    import oscarm

    with tempfile.TemporaryDirectory() as root:
        os.environ["OSCARM_GENERATED_DIR"] = root
        model = oscarm.compile_model()
        results = {"machine": machine(), "single_state_us": single_state(model), "batch": batch(model),
                   "regeneration": regeneration()}
    if not skip_build:
        results["cxx_build"] = cxx_build()
    return results


def markdown(r: dict) -> str:
    s = r["single_state_us"]
    lean = s["oscarm lean (Workspace)"]
    lines = ["### One call of all terms, one state", "",
             "| implementation | µs per call | ratio to oscarm lean |", "|---|---:|---:|"]
    for k, t in s.items():
        lines.append(f"| {k} | {t:.2f} | {t / lean:.2f} |")
    b = r["batch"]
    lines += ["", f"### Batch of {b['states']:,} states (all terms but K, D; {b['bytes_per_state']} B per state moved)", "",
              "| implementation | ns per state | Pinocchio / this | implied bandwidth |", "|---|---:|---:|---:|"]
    labels = {"fast": "fast path (8 states per vector)", "reference": "reference path (CasADi's C, one state a call)"}
    for path in ("fast", "reference"):
        for t in (1, 2):
            ns = b[f"{path}_ns_per_state_{t}t"]
            lines.append(f"| oscarm batch, {labels[path]}, {t} thread{'s' if t > 1 else ''} | {ns:.1f} | "
                         f"{b['pinocchio_ns_per_state'] / ns:.0f}x | {b[f'{path}_bandwidth_GBps_{t}t']:.1f} GB/s |")
    lines.append(f"| Pinocchio from a Python loop ({b['pinocchio_subset']} states, extrapolated) | "
                 f"{b['pinocchio_ns_per_state']:.0f} | 1x | |")
    g = r["regeneration"]
    lines += ["", "### Regeneration after a parameter change", "",
              f"describe (xacro, yourdfpy, Pinocchio) {g['describe_s']:.2f} s + derive, generate C, compile "
              f"{g['derive_codegen_compile_s']:.2f} s = **{g['total_s']:.2f} s**"]
    if "cxx_build" in r:
        c = r["cxx_build"]
        lines += ["", "### One-time C++ build of the bridge", "",
                  f"{c['wall_s']:.0f} s wall, {c['peak_rss_GiB']:.2f} GiB peak resident memory (largest process)"]
    m = r["machine"]
    lines += ["", f"Machine: {m['cpu']}, {m['cores']} cores; Python {m['python']}, numpy {m['numpy']}, "
                  f"casadi {m['casadi']}, Pinocchio {m['pinocchio']}, {m['cc']}."]
    return "\n".join(lines)
