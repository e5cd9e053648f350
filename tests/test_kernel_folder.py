"""The closed loop as a stage of its own: generate -> build -> load -> run, apart.

A kernel folder is self-contained: loaded by :func:`oscarm.runtime.load_closed_loop` with
CasADi and Pinocchio unimportable and no C compiler on PATH, it returns what the building
layer's Simulator returns, bit for bit; a folder that travelled without its library is built
from its sources alone; a CPU without the build's features, another experiment structure, an
old argument struct or too large a request is refused in one line.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import textwrap
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from test_bad_input import assert_one_line_error, run_cli

from oscarm import FileProblem, InvalidValue, OscarmError
from oscarm.cli import main
from oscarm.experiment import Experiment, Gains
from oscarm.manifest import LIBRARY, MANIFEST, loop_layouts
from oscarm.records import FrozenDict
from oscarm.runtime import load, load_closed_loop
from oscarm.runtime.build import write_manifest
from oscarm.simulation import Simulator

#: Numeric fields all differ from the defaults: they must reach the kernel from the experiment.
EXPERIMENT = Experiment(horizon=0.4, T=0.002, dt=0.001, step=(0.01, -0.02), delay=True, noise_std=2e-4, noise_seed=7,
                        initial_base_offset=0.003, initial_base_velocity=-0.01, quantization=1e-5,
                        initial_joints={"theta1": 0.7, "theta2": 1.4})
GAINS = Gains.of(np.array([[20.0], [35.0], [60.0]]), np.array([[8.0], [12.0], [15.0]]), 0.3)
FIELDS = ("H", "Hd", "e", "q", "v", "tau", "base", "x_eq", "H0", "t", "gains")
METRICS = ("rms", "settling_time", "overshoot", "steady_state_error", "base_rms", "base_peak", "effort_rms",
           "diverged", "diverged_at")
#: Run a script with CasADi and Pinocchio unimportable and nothing on PATH (no compiler).
ISOLATED = "import sys\nsys.modules['casadi'] = None\nsys.modules['pinocchio'] = None\n"


@pytest.fixture(scope="module")
def simulator():
    return Simulator(EXPERIMENT)


def _arrays(result) -> dict[str, np.ndarray]:
    out = {name: np.asarray(getattr(result, name)) for name in FIELDS}
    out.update({f"metric_{name}": np.asarray(result.metrics[name]) for name in METRICS})
    return out


def _run_isolated(script: str, tmp_path: Path, **paths) -> subprocess.CompletedProcess:
    env = {"PATH": str(tmp_path / "empty"), "HOME": str(tmp_path), "OPENBLAS_NUM_THREADS": "1"}
    (tmp_path / "empty").mkdir(exist_ok=True)
    body = ISOLATED + textwrap.dedent(script).format(**{k: repr(str(v)) for k, v in paths.items()})
    return subprocess.run([sys.executable, "-c", body], capture_output=True, text=True, env=env, cwd=tmp_path)


RUN_AND_SAVE = """
import shutil
import numpy as np
from oscarm.experiment import Experiment, Gains
from oscarm.runtime import load_closed_loop
assert shutil.which("cc") is None and shutil.which("gcc") is None
for name in ("casadi", "pinocchio"):
    try:
        __import__(name)
    except ImportError:
        pass
    else:
        raise SystemExit(name + " is importable")
loop = load_closed_loop({folder})
experiment = Experiment(horizon=0.4, T=0.002, dt=0.001, step=(0.01, -0.02), delay=True, noise_std=2e-4, noise_seed=7,
                        initial_base_offset=0.003, initial_base_velocity=-0.01, quantization=1e-5,
                        initial_joints={{"theta1": 0.7, "theta2": 1.4}})
r = loop.run(Gains.of(np.array([[20.0], [35.0], [60.0]]), np.array([[8.0], [12.0], [15.0]]), 0.3), experiment)
out = {{name: np.asarray(getattr(r, name)) for name in {fields}}}
out.update({{"metric_" + name: np.asarray(r.metrics[name]) for name in {metrics}}})
np.savez({out}, **out)
print(sorted(m for m, mod in sys.modules.items()
             if mod is not None and m.split(".")[0] in ("casadi", "pinocchio", "xacro", "yourdfpy")))
"""


def test_loaded_kernel_runs_alone_and_equals_the_simulator_bit_for_bit(simulator, tmp_path):
    folder = tmp_path / simulator.loop.folder.name
    shutil.copytree(simulator.loop.folder, folder)  # another place: nothing else of the checkout is used
    script = RUN_AND_SAVE.replace("{fields}", repr(FIELDS)).replace("{metrics}", repr(METRICS))
    proc = _run_isolated(script, tmp_path, folder=folder, out=tmp_path / "alone.npz")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"
    alone = np.load(tmp_path / "alone.npz")
    expected = _arrays(simulator.run(GAINS))
    assert set(alone) == set(expected)
    for name, value in expected.items():
        assert np.array_equal(alone[name], value, equal_nan=True), name


def test_numeric_fields_come_from_the_experiment_given(simulator):
    """One folder, two experiments of its structure: each run equals a Simulator built for it."""
    other = replace(EXPERIMENT, horizon=0.3, step=(-0.005, 0.004), noise_seed=8, initial_base_offset=-0.002)
    assert other.structural_key() == EXPERIMENT.structural_key()
    from_folder = load_closed_loop(simulator.loop.folder).run(GAINS, other, p_plant=simulator.p_plant)
    built = Simulator(other)
    assert built.loop.folder == simulator.loop.folder
    for name, value in _arrays(built.run(GAINS)).items():
        assert np.array_equal(_arrays(from_folder)[name], value, equal_nan=True), name
    assert from_folder.t[-1] == pytest.approx(0.3)


def test_a_folder_without_its_library_is_built_from_its_sources_alone(simulator, tmp_path):
    folder = tmp_path / simulator.loop.folder.name
    shutil.copytree(simulator.loop.folder, folder)
    (folder / LIBRARY).unlink()
    with pytest.raises(FileProblem, match=f"{LIBRARY} is missing"):
        load_closed_loop(folder)
    script = """
    from oscarm.runtime.build import compile_folder
    manifest = compile_folder({folder})
    print(manifest["build"]["compiler_version"])
    """
    env_path = Path(shutil.which("cc")).parent
    proc = subprocess.run(
        [sys.executable, "-c", ISOLATED + textwrap.dedent(script).format(folder=repr(str(folder)))],
        capture_output=True, text=True, env={"PATH": str(env_path), "HOME": str(tmp_path)}, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    rebuilt = load_closed_loop(folder).run(GAINS, EXPERIMENT, p_plant=simulator.p_plant)
    for name, value in _arrays(simulator.run(GAINS)).items():
        assert np.array_equal(_arrays(rebuilt)[name], value, equal_nan=True), name


def test_a_library_built_for_other_cpu_features_is_rebuilt(simulator, tmp_path):
    """compile_folder is the cure the load error names: it rebuilds when this CPU lacks a
    feature the recorded build needs, even though the library matches its checksum."""
    from oscarm.runtime.build import compile_folder

    folder = tmp_path / simulator.loop.folder.name
    shutil.copytree(simulator.loop.folder, folder)
    manifest = json.loads((folder / MANIFEST).read_text())
    manifest["build"]["target_features"] += ["avx_10_9"]
    write_manifest(folder, manifest)  # as another machine's build would have sealed it
    with pytest.raises(OscarmError, match="compile_folder"):
        load_closed_loop(folder)
    assert "avx_10_9" not in compile_folder(folder)["build"]["target_features"]
    assert load_closed_loop(folder).run(GAINS, EXPERIMENT).metrics["rms"].shape == (3, 2)


def test_a_cpu_without_the_build_features_is_refused_in_one_line(simulator, tmp_path):
    folder = tmp_path / simulator.loop.folder.name
    shutil.copytree(simulator.loop.folder, folder)
    manifest = json.loads((folder / MANIFEST).read_text())
    needed = manifest["build"]["target_features"]
    assert "sse2" in needed  # the resolved target of any x86-64 build
    manifest["build"]["target_features"] = needed + ["avx_10_9"]
    write_manifest(folder, manifest)
    with pytest.raises(OscarmError) as info:
        load_closed_loop(folder)
    message = str(info.value)
    assert "\n" not in message and "lacks avx_10_9" in message and "needs the CPU features" in message
    assert "sse2" in message  # both sets are named


def test_another_structure_is_refused_by_name(simulator):
    with pytest.raises(InvalidValue, match=r"mode = 'continuous' \(kernel: 'sampled'\)"):
        simulator.loop.run(GAINS, replace(EXPERIMENT, mode="continuous", delay=False, noise_std=0.0, quantization=0.0))
    with pytest.raises(OscarmError, match=r"another experiment structure: .*delay = False \(kernel: True\)"):
        simulator.loop.run(GAINS)  # the default Experiment has no delay


def test_an_old_argument_struct_is_refused(simulator, monkeypatch):
    import ctypes

    import oscarm.runtime.simulation as simulation

    class Shorter(ctypes.Structure):
        _fields_ = simulation.LoopArgs._fields_[:-1]

    monkeypatch.setattr(simulation, "LoopArgs", Shorter)
    with pytest.raises(FileProblem, match="argument struct"):
        load_closed_loop(simulator.loop.folder)


def test_a_dynamics_folder_is_not_a_kernel():
    import oscarm

    model = oscarm.compile_model()
    with pytest.raises(InvalidValue, match="is not a closed-loop kernel"):
        load_closed_loop(model.folder)


def test_stored_trajectories_are_bounded_up_front(simulator, monkeypatch):
    import oscarm.runtime.simulation as simulation

    monkeypatch.setattr(simulation, "MAX_TRAJECTORY_BYTES", 10_000)
    with pytest.raises(OscarmError, match=r"needs .* GB \(bound .*\): keep only the metrics"):
        simulator.run(GAINS)
    assert simulator.run(GAINS, store_trajectories=False).H is None
    assert simulator.run(GAINS, allow_large=True).H.shape == (3, 201, 2)


def test_the_kernel_carries_its_start_state_dynamics_and_layouts(simulator):
    loop = simulator.loop
    assert set(loop.model.signatures) == {"K", "D", "g", "tip", "tip_placement", "J", "M"}
    assert loop.model.parametric
    manifest = loop.manifest
    expected = loop_layouts(3, 2, "cctc", True, len(loop.parameter_names))
    assert {k: v.to_json() for k, v in expected.items()} == manifest["closed_loop"]["layouts"]
    assert dict(loop.layouts) == expected
    # Its structure is the experiment's, the kernel "auto" resolved to for this model (nq = 3).
    assert manifest["closed_loop"]["structure"] == dict(EXPERIMENT.structural_key(), kernel="expanded")
    # The kernel's own tip equals the dynamics folder's.
    dynamics = load(__import__("oscarm").generate(simulator.description, parametric=True))
    q = np.array([0.01, 0.4, 1.1])
    np.testing.assert_array_equal(loop.model.tip(q), dynamics.tip(q))
    # No driver is left unused: the step has no 8-lane batch version.
    source = (loop.folder / "oscarm_model.c").read_text()
    assert "oscarm_step_soa8" not in source and "oscarm_loop_soa8" in source


def test_every_value_the_emitted_step_computes_is_read(simulator):
    """The dead-value pass: no value of the 8-lane step is computed and then ignored."""
    import re

    source = (simulator.loop.folder / "oscarm_model.c").read_text()
    start = source.index("static void oscarm_loop_soa8(")
    body = source[start:source.index("\n}\n", start)]
    defined = re.findall(r"const double (v\d+|r\d+) =", body)
    assert len(defined) > 300
    unread = [name for name in defined if len(re.findall(rf"\b{name}\b", body)) < 2]
    assert unread == []


def test_results_and_experiments_are_immutable(simulator):
    result = simulator.run(GAINS)
    with pytest.raises(ValueError):
        result.H[0, 0, 0] = 1.0
    with pytest.raises(TypeError):
        result.metrics["rms"] = None
    with pytest.raises(AttributeError):
        result.H = None
    with pytest.raises(TypeError):
        EXPERIMENT.initial_joints["theta1"] = 0.0
    assert isinstance(EXPERIMENT.model_error, FrozenDict)
    with pytest.raises(ValueError):
        GAINS.Kp[0, 0] = 1.0
    # Arrays cannot be made writable again, and a mapping cannot be refilled.
    for array in (result.H, result.metrics["rms"], GAINS.Kp, result.x_eq):
        with pytest.raises(ValueError):
            array.flags.writeable = True
    with pytest.raises(TypeError):
        EXPERIMENT.model_error.update(m2=2.0)
    EXPERIMENT.initial_joints.__init__(theta3=1.0)
    assert "theta3" not in EXPERIMENT.initial_joints
    # Experiments are values: equal (whatever the order of a mapping's keys), hashable, picklable.
    import pickle

    swapped = replace(EXPERIMENT, initial_joints={"theta2": 1.4, "theta1": 0.7})
    assert swapped == EXPERIMENT and hash(swapped) == hash(EXPERIMENT) and len({swapped, EXPERIMENT}) == 1
    assert pickle.loads(pickle.dumps(EXPERIMENT)) == EXPERIMENT


def test_gains_for_another_number_of_axes_are_refused(simulator):
    with pytest.raises(OscarmError, match="gains have 3 axes; the task has 2"):
        simulator.run(Gains.of([1.0, 2.0, 3.0], [1.0, 2.0, 3.0], [0.0, 0.0, 0.0], m=3))


def test_cli_generates_a_kernel_apart(capsys):
    args = ["generate", "--closed-loop", "--mode", "continuous", "--disturbance", "impulse", "--json"]
    assert main(args) == 0
    first = json.loads(capsys.readouterr().out)
    assert main(args) == 0
    second = json.loads(capsys.readouterr().out)
    assert set(first) == {"folder", "hash", "cache_hit"}
    assert second["cache_hit"] is True and first["folder"] == second["folder"]
    assert Path(first["folder"]).name.endswith(first["hash"])
    loop = load_closed_loop(first["folder"])
    assert loop.structure["mode"] == "continuous" and loop.structure["disturbance"] == "impulse"
    assert Simulator(Experiment(mode="continuous", disturbance="impulse")).loop.folder == Path(first["folder"])


@pytest.mark.parametrize("args, fragment", [
    (["--mode", "continuous"], "--mode is an experiment option: add --closed-loop"),
    (["--closed-loop", "--mode", "fast"], "unknown mode 'fast'"),
    (["--closed-loop", "--horizon", "inf"], "horizon is infinite"),
    (["--closed-loop", "--T", "1e-320"], "samples of"),
    (["--closed-loop", "--noise-seed", "-1"], "noise_seed must be an integer >= 0"),
])
def test_cli_generate_bad_experiment_options(args, fragment, capsys):
    assert_one_line_error(*run_cli(["generate", *args], capsys), fragment)
