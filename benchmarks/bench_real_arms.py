"""oscarm at real-arm scale against Pinocchio in C++ and from Python, in one run (BENCHMARKS.md).

Five models, from the paper's to a 7-DOF arm with a gripper, each on a spring-mounted base:

- nq = 3: the built-in default (the paper's 2R on a prismatic base);
- nq = 4: ``tests/fixtures/planar3r.toml`` (a planar 3R);
- nq = 7: ``tests/fixtures/ur5.toml`` (the UR5 of example-robot-data on a vertical slider);
- nq = 8: the Panda arm without its hand on the same slider (example-robot-data's panda.urdf
  with the hand's links and joints removed, written to a temporary folder at run time);
- nq = 9: ``tests/fixtures/panda.toml`` (the Panda with its hand: one finger mimics the other).

Per model:

1. **Generation**, in a fresh process and an empty generated folder: describing the model
   (xacro, checks, Pinocchio), generating and compiling the dynamics functions (the baked
   variant, as ``oscarm generate`` does), then the closed-loop kernel simulate uses (its own
   derivation, the step Function, the emitted C and its build); seconds of each, the C's size
   and the peak resident memory of the Python process and of the largest compiler process.
2. **One lean call of all terms** (M, nle, g, C, J, J-dot, tip; ``Workspace``) at the start
   pose, beside numeric Pinocchio computing the same terms from Python and from C++.
3. **Closed-loop steps/s**: continuous-mode exact CCTC (the controller in all four RK4 stages),
   2 s at dt = 1 ms (2,000 steps), step reference (the default step per axis), for 1,000
   random designs on 2 threads (Kp ~ U(10, 50), Kd ~ U(5, 40), Ki = 0, seed 0; none may
   diverge, or a design stopped early would count steps not taken) and for the first of them
   alone; the best of 3 runs each, ours and the peers' alike. Beside it the same closed loop written against
   numeric Pinocchio in C++ (``benchmarks/peer/pinocchio_cctc.cpp``, built by this benchmark
   with CMake against the libpinocchio of the pin wheel this environment imports, linking its
   parser library, -O3 without -march=native; 1,000 designs on 2 std::threads) and from Python
   (a Python RK4 loop; timed on 200 steps, extrapolated). The C++ peer's trajectory of the
   first design is compared with ours sample by sample: the benchmark stops if they differ by
   more than 1e-9 (rad or m), so both sides provably compute the same closed loop.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import timeit
from pathlib import Path
from xml.etree import ElementTree

import numpy as np

REPO = Path(__file__).resolve().parents[1]
FIXTURES = REPO / "tests" / "fixtures"
PEER_SOURCE = Path(__file__).resolve().parent / "peer"
PEER_BUILD = Path(__file__).resolve().parent / ".build"
N_STEPS = 2000
DT = 1e-3
BATCH = 1000
THREADS = 2
PYTHON_STEPS = 200
#: Timings are the best of this many runs, ours and the C++ peer's alike.
REPEATS = 3
#: The C++ peer and ours must agree on the first design's trajectory to this (rad or m).
AGREEMENT = 1e-9


def _best(fn, number=1, repeat=3) -> float:
    return min(timeit.repeat(fn, number=number, repeat=repeat)) / number


def panda_arm_model(folder: Path) -> Path:
    """A parameter file for the Panda arm without its hand on the spring slider, in ``folder``."""
    from oscarm.urdf.packages import package_share

    panda = package_share("example-robot-data") / "robots" / "panda_description" / "urdf" / "panda.urdf"
    root = ElementTree.parse(panda).getroot()
    hand = {"panda_hand", "panda_leftfinger", "panda_rightfinger", "panda_hand_tcp"}
    for element in list(root):
        if element.tag == "link" and element.get("name") in hand:
            root.remove(element)
        elif element.tag == "joint" and element.find("child").get("link") in hand:
            root.remove(element)
    ElementTree.ElementTree(root).write(folder / "panda_arm.urdf")
    wrapper = (FIXTURES / "panda_on_slider.urdf.xacro").read_text()
    wrapper = wrapper.replace("$(find example-robot-data)/robots/panda_description/urdf/panda.urdf", "panda_arm.urdf")
    (folder / "panda_arm_on_slider.urdf.xacro").write_text(wrapper)
    params = (FIXTURES / "panda.toml").read_text()
    params = (params.replace('name = "panda_on_slider"', 'name = "panda_arm_on_slider"')
              .replace('xacro = "panda_on_slider.urdf.xacro"', 'xacro = "panda_arm_on_slider.urdf.xacro"')
              .replace('tip_frame = "panda_hand_tcp"', 'tip_frame = "panda_link8"')
              .replace("panda_finger_joint1 = 0.02\n", ""))
    (folder / "panda_arm.toml").write_text(params)
    return folder / "panda_arm.toml"


def models(folder: Path) -> list[tuple[str, Path | None]]:
    return [("2R (default)", None), ("planar 3R", FIXTURES / "planar3r.toml"), ("UR5", FIXTURES / "ur5.toml"),
            ("Panda arm", panda_arm_model(folder)), ("Panda + hand", FIXTURES / "panda.toml")]


_GENERATION = r"""
import json, resource, sys, time
from pathlib import Path
started = time.perf_counter()
from oscarm.experiment import Experiment
from oscarm.generation import generate, generate_closed_loop, loop_variant
from oscarm.urdf import load_description
imported = time.perf_counter()
description = load_description(sys.argv[1] or None)
described = time.perf_counter()
dynamics = generate(description)
generated = time.perf_counter()
variant = loop_variant(description)
kernel = generate_closed_loop(description, Experiment(mode="continuous"), variant=variant)
built = time.perf_counter()
def c_bytes(folder):
    return sum(f.stat().st_size for f in Path(folder).glob("*.c"))
# A child's peak resident memory counts what it shared with this process when forked, so the
# compiler's is measured by building the kernel's library again from a fresh interpreter (the
# largest of its compiler processes, one per compilation unit).
import shutil, subprocess, tempfile
from oscarm.runtime.build import SOURCE
with tempfile.TemporaryDirectory() as tmp:
    shutil.copy(Path(kernel.folder) / SOURCE, tmp)
    build = ("import sys; from pathlib import Path; from oscarm.runtime.build import compile_library; "
             "compile_library(Path(sys.argv[1]))")
    peak = subprocess.run([sys.executable, "-c", "import resource, subprocess, sys; "
                           "subprocess.run([sys.executable, '-c', sys.argv[1], sys.argv[2]], check=True); "
                           "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)", build, tmp],
                          check=True, capture_output=True, text=True).stdout
print(json.dumps({
    "nq": description.nq, "variant": variant,
    "import_s": imported - started, "describe_s": described - imported,
    "dynamics_s": generated - described, "dynamics_compile_s": dynamics.manifest["build"]["seconds"],
    "kernel_s": built - generated, "kernel_compile_s": kernel.manifest["build"]["seconds"],
    "dynamics_c_bytes": c_bytes(dynamics.folder), "kernel_c_bytes": c_bytes(kernel.folder),
    "python_peak_MiB": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    "compiler_peak_MiB": int(peak) / 1024,
}))
"""


def generation(params: Path | None, root: Path) -> dict:
    """Generate one model in a fresh process and the (empty) generated folder ``root``."""
    env = dict(os.environ, OSCARM_GENERATED_DIR=str(root))
    out = subprocess.run([sys.executable, "-c", _GENERATION, str(params or "")], env=env, check=True,
                         capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


class _Reduction:
    """q_all = S q + c for the model with every joint its own coordinate (S = I without mimic)."""

    def __init__(self, description):
        self.S, self.c = description.structure.mimic_map()
        self.identity = not description.structure.mimic


def _stiffness_damping(description) -> tuple[np.ndarray, np.ndarray]:
    from oscarm.verify import _Reference

    reference = _Reference(description)
    return reference.K, reference.D


def lean_call(params: Path | None, q: np.ndarray) -> dict:
    """µs per call of all terms: ours (Workspace) and Pinocchio from Python (same terms)."""
    import pinocchio as pin
    from bench_dynamics import pinocchio_all_terms

    import oscarm
    from oscarm.urdf import frame_index, load_description

    description = load_description(params)
    model = oscarm.compile_model(params)
    v = np.linspace(0.1, -0.4, description.nq)
    ws = model.workspace("terms")
    reduction = _Reduction(description)
    pmodel = description.pinocchio_model(mimic=False)
    data = pmodel.createData()
    tip = frame_index(pmodel, description.params.tip_frame)

    def pinocchio_terms():
        pinocchio_all_terms(pin, pmodel, data, tip, reduction.S @ q + reduction.c, reduction.S @ v)

    return {"ours_us": _best(lambda: ws(q, v), 20000, 5) * 1e6, "pinocchio_python_us": _best(pinocchio_terms, 2000, 5) * 1e6}


def python_pinocchio(description, s0: np.ndarray, Hd: np.ndarray, K: np.ndarray, D: np.ndarray, Kp: np.ndarray,
                     Kd: np.ndarray) -> float:
    """Steps/s of the same closed loop on numeric Pinocchio in a Python RK4 loop."""
    import pinocchio as pin

    from oscarm.urdf import frame_index

    reduction = _Reduction(description)
    S, c = reduction.S, reduction.c
    model = description.pinocchio_model(mimic=False)
    data = model.createData()
    tip = frame_index(model, description.params.tip_frame)
    rows = list(description.task_rows)
    nq, m = description.nq, len(rows)
    lwa, zero = pin.LOCAL_WORLD_ALIGNED, np.zeros(model.nv)

    def rhs(z):
        q, v = z[:nq], z[nq:2 * nq]
        qa, va = S @ q + c, S @ v
        pin.forwardKinematics(model, data, qa, va, zero)
        pin.computeJointJacobians(model, data)
        H = pin.updateFramePlacement(model, data, tip).translation[rows]
        J = pin.getFrameJacobian(model, data, tip, lwa)[rows] @ S
        Jdv = pin.getFrameClassicalAcceleration(model, data, tip, lwa).linear[rows]
        e = Hd - H
        a = Kd * -(J @ v) + Kp * e - Jdv
        tau = S.T @ pin.rnea(model, data, qa, va, S @ (J.T @ np.linalg.solve(J @ J.T, a))) + K @ q + D @ v
        force = tau - K @ q - D @ v
        if reduction.identity:
            qdd = pin.aba(model, data, qa, va, force)
        else:
            M = pin.crba(model, data, qa)
            M = S.T @ (np.triu(M) + np.triu(M, 1).T) @ S
            qdd = np.linalg.solve(M, force - S.T @ pin.nonLinearEffects(model, data, qa, va))
        return np.concatenate([v, qdd, e])

    def run():
        z = np.concatenate([s0[:2 * nq], np.zeros(m)])
        for _ in range(PYTHON_STEPS):
            k1 = rhs(z)
            k2 = rhs(z + DT / 2 * k1)
            k3 = rhs(z + DT / 2 * k2)
            k4 = rhs(z + DT * k3)
            z = z + DT / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

    return PYTHON_STEPS / _best(run)


def peer_executable() -> Path:
    """Build the C++ peer once per source and Pinocchio version (CMake, -O3, no -march=native)."""
    import cmeel
    import pinocchio

    sources = b"".join(p.read_bytes() for p in sorted(PEER_SOURCE.iterdir()) if p.is_file())
    digest = hashlib.sha256(sources + pinocchio.__version__.encode()).hexdigest()[:16]
    build = PEER_BUILD / f"pinocchio-peer-{digest}"
    exe = build / "pinocchio_cctc"
    if exe.is_file():
        return exe
    prefix = Path(cmeel.__path__[0]).parent / "cmeel.prefix"
    cmake = shutil.which("cmake", path=str(Path(sys.executable).parent)) or "cmake"
    PEER_BUILD.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=PEER_BUILD) as tmp:
        for step in ([cmake, "-S", str(PEER_SOURCE), "-B", tmp, f"-DCMAKE_PREFIX_PATH={prefix}"],
                     [cmake, "--build", tmp, "-j", "2"]):
            done = subprocess.run(step, capture_output=True, text=True)
            if done.returncode:
                tail = "\n".join((done.stdout + done.stderr).strip().splitlines()[-20:])
                raise SystemExit(f"building the C++ Pinocchio peer failed ({' '.join(step[:2])} ...):\n{tail}")
        if build.exists():
            shutil.rmtree(build)
        shutil.copytree(tmp, build)
    return exe


def cpp_pinocchio(description, s0, Hd, K, D, Kp, Kd, ours_q: np.ndarray) -> dict:
    """The C++ peer on the same problem; checks its first trajectory against ours."""
    reduction = _Reduction(description)
    nq, rows = description.nq, list(description.task_rows)
    m = len(rows)
    g = description.params.parameters[description.params.gravity_parameter].value
    gravity = g * np.asarray(description.params.gravity_direction, float)
    with tempfile.TemporaryDirectory() as tmp:
        urdf = Path(tmp) / "model.urdf"
        urdf.write_text(description.pinocchio_xml)
        tokens = [str(urdf), description.params.tip_frame, *gravity, reduction.S.shape[0], nq, m, *rows,
                  *reduction.S.ravel(), *reduction.c, *K.ravel(), *D.ravel(), *s0[:nq], *Hd, DT, N_STEPS, len(Kp)]
        for kp, kd in zip(Kp, Kd):
            tokens += [*kp, *kd, *np.zeros(m)]
        tokens += [THREADS, REPEATS]
        problem = Path(tmp) / "problem.txt"
        problem.write_text(" ".join(repr(float(t)) if isinstance(t, (float, np.floating)) else str(t) for t in tokens))
        out = subprocess.run([str(peer_executable()), str(problem), str(Path(tmp) / "q.bin")], check=True,
                             capture_output=True, text=True).stdout
        q = np.fromfile(Path(tmp) / "q.bin").reshape(-1, nq)
    result = json.loads(out)
    result["max_abs_difference"] = float(np.max(np.abs(q - ours_q)))
    if not result["max_abs_difference"] <= AGREEMENT:
        raise SystemExit(f"{description.params.name}: the C++ peer's trajectory differs from ours by "
                         f"{result['max_abs_difference']:.3g} (> {AGREEMENT:g}): they do not compute the same closed loop")
    return result


def closed_loop(params: Path | None) -> dict:
    from bench_closed_loop import machine_instructions

    from oscarm.experiment import Experiment, Gains
    from oscarm.simulation import Simulator

    sim = Simulator(Experiment(mode="continuous"), params=params)
    description = sim.description
    m = len(description.task_rows)
    rng = np.random.default_rng(0)
    Kp, Kd = rng.uniform(10, 50, (BATCH, m)), rng.uniform(5, 40, (BATCH, m))
    designs = Gains.of(Kp, Kd, 0.0)
    # One trajectory: the first design, as the C++ peer times it.
    assert sim.experiment.n_samples == N_STEPS and sim.experiment.T == DT  # what the ratios count
    prep = sim.loop._prepare(sim.experiment, sim.p_plant[None, :])
    inputs = dict(prep["inputs"], gains=sim.loop.gain_array(Gains.of(Kp[:1], Kd[:1], 0.0), sim.experiment))
    ours_one = N_STEPS / _best(lambda: sim.loop._call(prep["s0"], inputs, sim.experiment, False, 1, "fast", False),
                               number=5, repeat=REPEATS)
    batch = sim.run(designs, store_trajectories=False, nthreads=THREADS)
    # A diverged design stops early in our kernel and would be counted as 2,000 steps.
    if batch.metrics["diverged"].any():
        raise SystemExit(f"{description.params.name}: {int(batch.metrics['diverged'].sum())} of the {BATCH} designs "
                         "diverged: the steps/s would count steps not taken")
    ours_batch = BATCH * N_STEPS / _best(lambda: sim.run(designs, store_trajectories=False, nthreads=THREADS),
                                         repeat=REPEATS)
    # The C++ peer times its one trajectory on the first design, and is checked against ours there.
    first = sim.run(Gains.of(Kp[:1], Kd[:1], 0.0))
    s0 = prep["s0"][0]
    Hd = prep["H0"][0] + prep["inputs"]["ref"][sim.loop.layouts["ref"].slices()["step"]]
    K, D = _stiffness_damping(description)
    cpp = cpp_pinocchio(description, s0, Hd, K, D, Kp, Kd, first.q[0])
    library = sim.loop.folder / "liboscarm_model.so"
    return {
        "variant": sim.variant, "q0": s0[:description.nq],
        "step_instructions": {lanes: machine_instructions(library, f"oscarm_loop_soa{lanes}").get("instructions")
                              for lanes in (1, 8)},
        "ours_one_steps_per_s": ours_one, "ours_batch_steps_per_s": ours_batch,
        "cpp_one_steps_per_s": N_STEPS / cpp["one_trajectory_s"], "cpp_batch_steps_per_s": BATCH * N_STEPS / cpp["batch_s"],
        "cpp_terms_us": cpp["terms_s"] * 1e6, "cpp_max_abs_difference": cpp["max_abs_difference"],
        "python_one_steps_per_s": python_pinocchio(description, s0, Hd, K, D, Kp[0], Kd[0]),
    }


@contextlib.contextmanager
def generated_root():
    """Set ``OSCARM_GENERATED_DIR`` as the benchmark goes (``set(path)``), restored at the end."""
    previous = os.environ.get("OSCARM_GENERATED_DIR")

    def set_root(path: Path) -> None:
        os.environ["OSCARM_GENERATED_DIR"] = str(path)

    try:
        yield set_root
    finally:
        if previous is None:
            os.environ.pop("OSCARM_GENERATED_DIR", None)
        else:
            os.environ["OSCARM_GENERATED_DIR"] = previous


def model_table(r: dict, nq):
    """The header, rule and row maker of a table with one column per model of ``r``."""
    labels = list(r)
    head = "| | " + " | ".join(f"{label} (nq = {nq(r[label])})" for label in labels) + " |"

    def row(name, fmt):
        return f"| {name} | " + " | ".join(fmt(r[label]) for label in labels) + " |"

    return head, "|---|" + "---:|" * len(labels), row


def run() -> dict:
    results = {}
    with tempfile.TemporaryDirectory() as tmp, generated_root() as set_root:
        folder, root = Path(tmp) / "models", Path(tmp) / "generated"
        folder.mkdir()
        peer_executable()
        for i, (label, params) in enumerate(models(folder)):
            # Timed from an empty folder, then reused by the speed measurements.
            set_root(root / str(i))
            entry = {"generation": generation(params, root / str(i))}
            entry.update(closed_loop(params))
            entry.update(lean_call(params, entry.pop("q0")))
            results[label] = entry
            print(f"real arms: {label} done", file=sys.stderr, flush=True)
    return results


def markdown(r: dict) -> str:
    head, rule, row = model_table(r, lambda e: e["generation"]["nq"])

    g = lambda e: e["generation"]  # noqa: E731
    lines = ["**Generation** (fresh process, empty generated folder)", "", head, rule,
             row("describe (xacro, checks, Pinocchio), s", lambda e: f"{g(e)['describe_s']:.2f}"),
             row("dynamics functions (baked): derive, write C, compile, s", lambda e: f"{g(e)['dynamics_s']:.1f}"),
             row("  of which compiling, s", lambda e: f"{g(e)['dynamics_compile_s']:.1f}"),
             row("closed-loop kernel: derive, step, emit, compile, s", lambda e: f"{g(e)['kernel_s']:.1f}"),
             row("  of which compiling, s", lambda e: f"{g(e)['kernel_compile_s']:.1f}"),
             row("kernel variant", lambda e: g(e)["variant"]),
             row("C source, dynamics / kernel, MB",
                 lambda e: f"{g(e)['dynamics_c_bytes'] / 1e6:.2f} / {g(e)['kernel_c_bytes'] / 1e6:.2f}"),
             row("peak memory, Python / compiler, MiB",
                 lambda e: f"{g(e)['python_peak_MiB']:.0f} / {g(e)['compiler_peak_MiB']:.0f}"),
             "", "**One call of all terms** (M, nle, g, C, J, J-dot, tip at the start pose), µs", "", head, rule,
             row("oscarm lean (Workspace)", lambda e: f"{e['ours_us']:.2f}"),
             row("Pinocchio C++ (same terms)", lambda e: f"{e['cpp_terms_us']:.2f} ({e['cpp_terms_us'] / e['ours_us']:.1f}x)"),
             row("Pinocchio from Python (same terms)",
                 lambda e: f"{e['pinocchio_python_us']:.2f} ({e['pinocchio_python_us'] / e['ours_us']:.1f}x)"),
             "", "**Closed-loop steps/s** (continuous-mode exact CCTC, RK4, 2,000 steps; in brackets: oscarm / peer)", "",
             head, rule,
             row("oscarm, one trajectory", lambda e: f"{e['ours_one_steps_per_s'] / 1e6:.2f} M"),
             row("Pinocchio C++, one trajectory",
                 lambda e: f"{e['cpp_one_steps_per_s'] / 1e6:.3f} M "
                           f"({e['ours_one_steps_per_s'] / e['cpp_one_steps_per_s']:.1f}x)"),
             row("Pinocchio from Python, one trajectory",
                 lambda e: f"{e['python_one_steps_per_s'] / 1e3:.2f} k "
                           f"({e['ours_one_steps_per_s'] / e['python_one_steps_per_s']:,.0f}x)"),
             row(f"oscarm, {BATCH:,} designs, {THREADS} threads", lambda e: f"{e['ours_batch_steps_per_s'] / 1e6:.1f} M"),
             row(f"Pinocchio C++, {BATCH:,} designs, {THREADS} threads",
                 lambda e: f"{e['cpp_batch_steps_per_s'] / 1e6:.2f} M "
                           f"({e['ours_batch_steps_per_s'] / e['cpp_batch_steps_per_s']:.1f}x)"),
             row("oscarm's compiled step, machine instructions, 1 / 8 lanes",
                 lambda e: f"{e['step_instructions'][1]:,} / {e['step_instructions'][8]:,}"),
             row("C++ peer against oscarm, largest q difference",
                 lambda e: f"{e['cpp_max_abs_difference']:.1e}")]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    res = run()
    print(json.dumps(res, indent=2, default=float))
    print(markdown(res))
