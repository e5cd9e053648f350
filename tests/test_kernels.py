"""The staged closed-loop kernel (Experiment.kernel = "staged") against independent paths.

The staged kernel emits one RK4 stage's work once and calls it per stage
(symbolic/templates/loop_staged.c); the expanded kernel emits the whole step. References:
CasADi's own generated step (the reference path, which is the expanded step's code), the
expanded kernel itself, and the plain-Python reference loop (runtime/reference_loop.py). The
tolerance is the issue's, 1e-12 of the signal's scale, absolute: the two kernels compute the
same operations, and round differently only where the expanded step's common subexpressions
merged values across the parts the staged kernel emits apart (a product then used once more is
not fused into a multiply-add; measured: the states bit for bit, the observed tip within an ulp).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from test_bad_input import assert_one_line_error, run_cli
from test_orientation import with_task_axes

import oscarm
from oscarm import OscarmError
from oscarm.errors import InvalidValue
from oscarm.experiment import STAGED_FROM_NQ, Experiment, Gains, auto_kernel
from oscarm.runtime.reference_loop import simulate_reference
from oscarm.simulation import Simulator

FIXTURES = Path(__file__).parent / "fixtures"
PLANAR3R = str(FIXTURES / "planar3r.toml")
HEAVE_PITCH = str(FIXTURES / "heave_pitch_2r.toml")
UR5 = str(FIXTURES / "ur5.toml")
PANDA = str(FIXTURES / "panda.toml")

#: Structures that exercise every part of the staged composition: both modes, both
#: controllers, the realism inputs (noise, quantisation, delay, limits), sub-steps (dt < T:
#: the sub-step's own composition), a passive base with base damping, a base of two joints
#: under a streamed sea (the stage's excitation read at its own stage time), feed-forward of
#: the stream in continuous mode, and a rotational task row.
CASES = {
    "2r-zn-sampled": (None, dict(controller="zn")),
    "2r-continuous-quintic": (None, dict(mode="continuous", reference="quintic", move_time=0.15)),
    "2r-dls-circle-nullspace-impulse": (None, dict(reference="circle", pseudo_inverse="dls", null_space_gain=5.0,
                                                   disturbance="impulse", disturbance_time=0.05)),
    "2r-realism-acctc-substeps": (None, dict(noise_std=1e-5, noise_seed=8, quantization=1e-4, delay=True,
                                             torque_limit=8.0, model_error={"m2": 1.2}, dt=5e-4)),
    "3r-passive-base-damping-continuous": (PLANAR3R, dict(mode="continuous", passive_base=True, base_damping_gain=1.0,
                                                          null_space_gain=1.0, initial_base_offset=0.005)),
    "heave-pitch-sea-substeps": (HEAVE_PITCH, dict(disturbance="sea", sea_Hs=0.05, sea_Tp=2.0, sea_seed=4, dt=5e-4)),
    "heave-pitch-anchor-feedforward-continuous": (HEAVE_PITCH, dict(
        mode="continuous", disturbance="anchor-sines", anchor_sines=[("heave", 0.004, 1.5, 0.3), ("pitch", 0.01, 0.7, 0.0)],
        excitation_feedforward=True)),
}


def _close(a, b, what):
    assert np.abs(a - b).max() <= 1e-12 * max(1.0, float(np.abs(b).max())), what


@pytest.mark.parametrize("name", list(CASES))
def test_the_staged_kernel_equals_casadis_generated_step(name):
    """Staged (fast: 8 lanes, 9 designs so one block is short; scalar) against CasADi's step."""
    params, fields = CASES[name]
    sim = Simulator(Experiment(horizon=0.5, kernel="staged", **fields), params, reference_path=True)
    assert sim.loop.structure["kernel"] == "staged"
    rng = np.random.default_rng(3)
    gains = Gains.of(rng.uniform(10, 50, (9, 2)), rng.uniform(5, 30, (9, 2)), rng.uniform(0, 5, (9, 2)))
    reference = sim.run(gains, path="reference")
    assert not reference.metrics["diverged"].any()  # a diverging design's end is chaotic, on any path
    for path in ("fast", "scalar"):
        staged = sim.run(gains, path=path)
        for key in ("H", "e", "q", "v", "tau", "base"):
            _close(getattr(staged, key), getattr(reference, key), (path, key))


def test_the_rotational_rows_of_the_staged_kernel_equal_casadis_step(tmp_path):
    params = with_task_axes(tmp_path, "planar3r", ["x", "y", "rz"])
    sim = Simulator(Experiment(horizon=0.5, kernel="staged", step=(0.01, -0.01, 0.1)), params, reference_path=True)
    gains = Gains.of([40.0, 30.0, 20.0], [10.0, 12.0, 9.0], [1.0, 0.0, 2.0], m=3)
    reference = sim.run(gains, path="reference")
    for path in ("fast", "scalar"):
        staged = sim.run(gains, path=path)
        for key in ("H", "e", "q", "tau"):
            _close(getattr(staged, key), getattr(reference, key), (path, key))


@pytest.mark.parametrize("params, mode", [(None, "sampled"), (PLANAR3R, "continuous")], ids=["2R sampled", "3R continuous"])
def test_staged_expanded_and_the_python_loop_agree_over_the_step_response(params, mode):
    """The issue's check on the small models: 2 s step response, every kernel path against the
    expanded kernel and the plain-Python reference loop, to 1e-12 |step| on the error."""
    runs = {}
    for kernel in ("expanded", "staged"):
        sim = Simulator(Experiment(mode=mode, kernel=kernel), params)
        assert sim.loop.structure["kernel"] == kernel
        runs[kernel] = {path: sim.run(Gains.of(40.0, 10.0, 3.0), path=path) for path in ("fast", "scalar")}
    expanded = runs["expanded"]["fast"]
    step = float(np.abs(expanded.experiment.step).max())
    model = oscarm.compile_model(params, parametric=True)
    p = np.array(list(expanded.provenance["parameters"].values()))
    q0, v0 = expanded.q[0, 0], expanded.v[0, 0]
    s0 = np.concatenate([q0, v0, np.zeros(2), model.tip(q0, p=p)])
    base = expanded.joint_names.index(sim.description.params.base_joint)
    states, obs = simulate_reference(sim.experiment, expanded.gains[0], model, p, p, s0, expanded.H0[0], expanded.x_eq[0],
                                     base)
    for kernel, paths in runs.items():
        for path, result in paths.items():
            # The same operations in the same order: the states bit for bit (README, "Two kernels").
            np.testing.assert_array_equal(result.q, expanded.q, err_msg=f"{kernel} {path}")
            assert np.abs(result.e - expanded.e).max() <= 1e-12 * step, (kernel, path)
            assert np.abs(result.e[0] - obs["e"]).max() <= 1e-12 * step, (kernel, path)
            nq = len(q0)
            assert np.abs(result.q[0] - states[:, :nq]).max() <= 1e-12 * max(1.0, np.abs(states[:, :nq]).max())


def test_a_designs_result_does_not_depend_on_its_batch_in_the_staged_kernel():
    """Bit for bit: one design alone (scalar path), and as lane 5 of a batch of 11 (8-lane blocks)."""
    sim = Simulator(Experiment(horizon=0.5, kernel="staged", disturbance="sine"), PLANAR3R)
    rng = np.random.default_rng(5)
    Kp, Kd, Ki = rng.uniform(10, 50, (11, 2)), rng.uniform(5, 30, (11, 2)), rng.uniform(0, 5, (11, 2))
    batch = sim.run(Gains.of(Kp, Kd, Ki))
    alone = sim.run(Gains.of(Kp[5:6], Kd[5:6], Ki[5:6]), path="scalar")
    for key in ("e", "q", "tau"):
        np.testing.assert_array_equal(getattr(batch, key)[5], getattr(alone, key)[0])


@pytest.mark.slow
@pytest.mark.parametrize("params", [UR5, PANDA], ids=["UR5", "Panda + hand"])
def test_the_real_arms_staged_kernel_equals_the_expanded_one(params):
    """The issue's check on the real arms: the 2 s step response of the staged kernel (what
    "auto" builds for them; continuous mode, the kernel tests/test_real_robots.py builds too)
    against the expanded one and the plain-Python reference loop, to 1e-12 |step| (the loop on
    the model's dynamics folder: parametric for the UR5, baked for the Panda, whose carriage
    merges non-affinely with its first link)."""
    mode = "continuous"
    auto = Simulator(Experiment(mode=mode), params)
    expanded = Simulator(Experiment(mode=mode, kernel="expanded"), params)
    assert auto.loop.structure["kernel"] == "staged" and expanded.loop.structure["kernel"] == "expanded"
    assert auto.loop.folder != expanded.loop.folder  # the kernel is in the hash
    gains = Gains.of([40.0, 30.0], [10.0, 12.0], [3.0, 0.0])
    ours, theirs = auto.run(gains), expanded.run(gains)
    step = float(np.abs(ours.experiment.step).max())
    assert not ours.metrics["diverged"][0]
    assert np.abs(ours.e - theirs.e).max() <= 1e-12 * step
    np.testing.assert_array_equal(ours.q, theirs.q)  # the same operations in the same order
    model = oscarm.compile_model(params, parametric=auto.loop.parametric)
    p = auto.description.params.vector() if auto.loop.parametric else None  # baked: compiled in
    assert model.parametric == (params == UR5)
    q0, v0 = ours.q[0, 0], ours.v[0, 0]
    s0 = np.concatenate([q0, v0, np.zeros(2), model.tip(q0, p=p)])
    base = auto.joint_names.index(auto.description.params.base_joint)
    states, obs = simulate_reference(auto.experiment, ours.gains[0], model, p, p, s0, ours.H0[0], ours.x_eq[0], base)
    assert np.abs(ours.e[0] - obs["e"]).max() <= 1e-12 * step
    nq = len(q0)
    assert np.abs(ours.q[0] - states[:, :nq]).max() <= 1e-12 * max(1.0, np.abs(states[:, :nq]).max())


def test_auto_picks_by_nq_and_the_kernel_is_in_the_structure():
    assert [auto_kernel(nq) for nq in (3, STAGED_FROM_NQ - 1, STAGED_FROM_NQ, 12)] == [
        "expanded", "expanded", "staged", "staged"]
    axes = ("x", "y")
    assert Experiment().resolve(axes, [1.0] * 3).structural_key()["kernel"] == "expanded"
    assert Experiment().resolve(axes, [1.0] * 7).structural_key()["kernel"] == "staged"
    assert Experiment(kernel="expanded").resolve(axes, [1.0] * 7).kernel == "expanded"
    sim = Simulator(Experiment(horizon=0.01, kernel="staged"))
    with pytest.raises(OscarmError, match=r"kernel = 'expanded' \(kernel: 'staged'\)"):
        sim.loop.run(experiment=Experiment(horizon=0.01))


def test_an_unknown_kernel_is_refused_in_one_line(capsys):
    with pytest.raises(InvalidValue, match="kernel"):
        Experiment(kernel="recursive")
    code, out, err = run_cli(["generate", "--closed-loop", "--kernel", "recursive", "--json"], capsys)
    assert_one_line_error(code, out, err, "kernel", "recursive", "staged")


def test_generate_records_the_kernel(capsys):
    code, out, err = run_cli(["generate", "--closed-loop", "--kernel", "staged", "--horizon", "0.1", "--json"], capsys)
    assert code == 0, err
    manifest = json.loads((Path(json.loads(out)["folder"]) / "manifest.json").read_text())
    assert manifest["closed_loop"]["structure"]["kernel"] == "staged"
    assert manifest["inputs"]["closed_loop"]["kernel"] == "staged"


def test_a_kernels_start_state_functions_run_casadis_code_alone():
    """A kernel folder's start-state functions (K, D, g, tip, tip_placement, J, M) have no emitted vector
    code (a fifth of a real arm's build, for a call per run): a batch runs CasADi's code, bit
    for bit the single calls, equal to the dynamics folder's fast path to 1e-13; asking for
    the fast path is refused in one line, and the C driver refuses it too."""
    import ctypes

    sim = Simulator(Experiment(horizon=0.01, kernel="staged"), PLANAR3R)
    model = sim.loop.model
    assert all(not sig.fast for sig in model.signatures.values())
    dynamics = oscarm.compile_model(PLANAR3R, parametric=True)
    p = sim.description.params.vector()
    Q = np.random.default_rng(2).uniform(-1, 1, (11, sim.description.nq))
    for name in ("g", "M", "J", "tip"):
        batch = getattr(model, name)(Q, p=p)
        for k in range(len(Q)):
            np.testing.assert_array_equal(batch[k], getattr(model, name)(Q[k], p=p))
        fast = getattr(dynamics, name)(Q, p=p)
        assert np.abs(batch - fast).max() <= 1e-13 * max(1.0, np.abs(fast).max()), name
    out = [np.empty((len(Q), 4, 4))]
    with pytest.raises(InvalidValue, match="M: this folder has no fast batch path") as info:
        model.batch("M", Q, np.ascontiguousarray(p), out=out, path="fast")
    assert "\n" not in str(info.value)
    # The C driver itself, called past the Python check: 1 (failed), nothing written.
    lib = model._lib
    sig = model.signatures["M"]
    out[0][:] = 7.0
    ins = (ctypes.c_void_p * 2)(Q.ctypes.data, p.ctypes.data)
    strides = (ctypes.c_longlong * 2)(Q.shape[1], 0)
    outs = (ctypes.c_void_p * 1)(out[0].ctypes.data)
    assert lib.oscarm_batch_fast(sig.index, len(Q), ins, strides, outs, (ctypes.c_longlong * 1)(16), 1) == 1
    assert np.all(out[0] == 7.0)
