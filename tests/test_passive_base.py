"""CCTC on a passive base (Experiment.passive_base, README "A passive base").

References: the closed-form solution of the linear error dynamics e'' + Kd e' + Kp e + Ki eps = 0
(a matrix exponential), numeric Pinocchio's forward dynamics (ABA) for the base's and the tip's
accelerations under the law's efforts, and the plain-Python reference loop
(runtime/reference_loop.py) for the compiled kernel.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.linalg import expm

import oscarm
from oscarm.errors import InvalidValue
from oscarm.experiment import Experiment, Gains
from oscarm.runtime.reference_loop import passive_base_efforts, simulate_reference
from oscarm.simulation import Simulator
from oscarm.urdf import load_description

PLANAR3R = str(Path(__file__).parent / "fixtures" / "planar3r.toml")
KP, KD, KI = 40.0, 10.0, 3.0


def _linear_error(step: np.ndarray, t: np.ndarray) -> np.ndarray:
    """e(t) of eps''' = -Ki eps - Kp eps' - Kd eps'' (e = eps') from (eps, e, e') = (0, step, 0), exactly."""
    A = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-KI, -KP, -KD]])
    out = np.empty((len(t), len(step)))
    for k, tk in enumerate(t):
        Phi = expm(A * tk)
        out[k] = Phi[1, 1] * step  # from (eps, e, e') = (0, step, 0): the (e, e) entry
    return out


@pytest.mark.parametrize("params", [None, PLANAR3R], ids=["2R (J* square)", "3R (J* 2x3)"])
def test_the_task_error_obeys_the_linear_closed_loop_and_the_base_gets_no_effort(params):
    experiment = Experiment(horizon=2.0, mode="continuous", passive_base=True, initial_base_offset=0.005)
    sim = Simulator(experiment, params)
    result = sim.run(Gains.of(KP, KD, KI))
    step = np.asarray(sim.experiment.step)
    t = np.arange(result.e.shape[1]) * experiment.T
    error = np.abs(result.e[0] - _linear_error(step, t)) / np.abs(step)
    assert error.max() <= 1e-9
    base = sim.joint_names.index(sim.description.params.base_joint)
    assert np.all(result.tau[0][:, base] == 0.0)  # exactly: no actuator there
    assert np.abs(result.base[0]).max() > 1e-3  # the base moves while the task is held (zero dynamics)
    assert not result.metrics["diverged"][0]


def _state(seed):
    rng = np.random.default_rng(seed)
    q = np.array([0.01, 0.3, 0.8, -0.5]) + rng.uniform(-0.2, 0.2, 4)
    return q, rng.uniform(-0.5, 0.5, 4), rng.uniform(-1, 1, 2)


@pytest.mark.parametrize("seed", range(5))
def test_the_law_gives_the_commanded_tip_acceleration_and_base_damping_only_moves_the_base(seed):
    """At seeded states of the 3R: numeric Pinocchio's ABA under the law's efforts gives
    H'' = a + Jdot v (the task as commanded) with and without base damping, and base damping
    changes the base's acceleration by -K_B v_p exactly (its null space allows it here)."""
    import pinocchio

    description = load_description(PLANAR3R)
    model = oscarm.compile_model(PLANAR3R, parametric=True)
    p = description.params.vector()
    pin = description.pinocchio_model()
    data = pin.createData()
    q, v, a = _state(seed)
    J, Jdot_v = model.J(q, p=p), model.Jdot(q, v, p=p) @ v
    K, D = model.K(p=p), model.D(p=p)
    accelerations = {}
    for kb in (0.0, 3.0):
        tau = passive_base_efforts(Experiment(passive_base=True, base_damping_gain=kb), model, p, J, a, q, v, (0,))
        assert tau[0] == 0.0
        qdd = pinocchio.aba(pin, data, q, v, tau - K @ q - D @ v)
        tip_acceleration = J @ qdd + Jdot_v
        np.testing.assert_allclose(tip_acceleration, a + Jdot_v, rtol=0, atol=1e-10 * max(1, np.abs(a).max()))
        accelerations[kb] = qdd[0]
    assert accelerations[3.0] - accelerations[0.0] == pytest.approx(-3.0 * v[0], rel=1e-9)


CASES = {
    "2R sampled": (None, dict(mode="sampled")),
    "2R continuous dls, ACCTC": (None, dict(mode="continuous", pseudo_inverse="dls", model_error={"m2": 1.2, "Kb": 0.9})),
    "3R continuous, null space and base damping": (PLANAR3R, dict(mode="continuous", null_space_gain=2.0,
                                                                  base_damping_gain=0.5)),
    "3R sampled, torque limits, dynamic J*+": (PLANAR3R, dict(mode="sampled", pseudo_inverse="dynamic",
                                                              torque_limit=3.0)),
}


@pytest.mark.parametrize("name", list(CASES))
def test_the_compiled_passive_loop_equals_the_reference_loop(name):
    params, options = CASES[name]
    experiment = Experiment(horizon=0.3, passive_base=True, initial_base_offset=0.004, **options)
    sim = Simulator(experiment, params)
    result = sim.run(Gains.of(KP, KD, KI))
    model = oscarm.compile_model(params, parametric=True)
    p = sim.description.params.vector()
    p_ctrl = p * np.array([experiment.model_error.get(n, 1.0) for n in sim.parameter_names])
    q0, v0 = result.q[0, 0], result.v[0, 0]
    s0 = np.concatenate([q0, v0, np.zeros(2), model.tip(q0, p=p_ctrl)])
    states, obs = simulate_reference(sim.experiment, result.gains[0], model, p, p_ctrl, s0, result.H0[0],
                                     result.x_eq[0], 0)
    nq = len(q0)
    ours = np.concatenate([result.q[0], result.v[0]], axis=1)
    assert np.max(np.abs(states[:, :2 * nq] - ours)) <= 1e-12 * max(1, np.abs(ours).max())
    for key in ("H", "e", "tau", "base"):
        assert np.max(np.abs(obs[key] - getattr(result, key)[0])) <= 1e-12 * max(1, np.abs(obs[key]).max()), key
    assert np.all(result.tau[0][:, 0] == 0.0)


def test_base_damping_leaves_the_task_and_lowers_the_base_motion_on_the_3r():
    runs = {kb: Simulator(Experiment(horizon=2.0, mode="continuous", passive_base=True, initial_base_offset=0.005,
                                     base_damping_gain=kb), PLANAR3R).run(Gains.of(KP, KD, KI)) for kb in (0.0, 0.5)}
    step = np.abs(np.asarray(Simulator(Experiment(horizon=0.01), PLANAR3R).experiment.step))
    assert np.max(np.abs(runs[0.5].e[0] - runs[0.0].e[0]) / step) <= 1e-9
    assert runs[0.5].metrics["base_rms"][0] < 0.9 * runs[0.0].metrics["base_rms"][0]


@pytest.mark.parametrize("fields, fragment", [
    (dict(passive_base=True, base_damping_gain=-1.0), "base_damping_gain must be >= 0"),
    (dict(passive_base="yes"), "passive_base"),
])
def test_bad_passive_base_fields_are_one_line(fields, fragment):
    with pytest.raises((InvalidValue, TypeError)) as info:
        Experiment(**fields)
    assert fragment in str(info.value) and "\n" not in str(info.value)


@pytest.mark.parametrize("params, fields, fragment", [
    (PLANAR3R, dict(base_damping_gain=1.0), "base_damping_gain damps a passive base"),
    (None, dict(passive_base=True, base_damping_gain=1.0), "(2 arm coordinates for 2 task axes: J* is square)"),
])
def test_base_damping_where_it_cannot_act_is_refused_before_a_build(params, fields, fragment, tmp_path, monkeypatch):
    monkeypatch.setenv("OSCARM_GENERATED_DIR", str(tmp_path))
    with pytest.raises(InvalidValue) as info:
        Simulator(Experiment(horizon=0.1, **fields), params)
    assert fragment in str(info.value) and "\n" not in str(info.value)
    assert not [p for p in tmp_path.iterdir() if "-loop-" in p.name]


def test_base_damping_with_damped_least_squares_leaves_the_tip_acceleration():
    """Near a singularity the DLS inverse is no generalised inverse: the null space comes from the
    exact one, so the tip still accelerates as the DLS command says, with or without K_B."""
    import pinocchio

    description = load_description(PLANAR3R)
    model = oscarm.compile_model(PLANAR3R, parametric=True)
    p = description.params.vector()
    pin = description.pinocchio_model()
    data = pin.createData()
    q, v, a = np.array([0.0, 0.4, 0.05, 0.02]), np.array([0.3, 0.2, -0.1, 0.4]), np.array([0.5, -0.3])
    J = model.J(q, p=p)
    K, D = model.K(p=p), model.D(p=p)
    tips = []
    for kb in (0.0, 3.0):
        options = dict(passive_base=True, pseudo_inverse="dls", dls_threshold=0.2, base_damping_gain=kb)
        tau = passive_base_efforts(Experiment(**options), model, p, J, a, q, v, (0,))
        tips.append(J @ pinocchio.aba(pin, data, q, v, tau - K @ q - D @ v))
    np.testing.assert_allclose(tips[1], tips[0], rtol=0, atol=1e-10)


def test_the_simulate_verb_names_the_passive_joints(capsys):
    from test_bad_input import run_cli

    code, out, err = run_cli(["simulate", "--passive-base", "--horizon", "0.2", "--json"], capsys)
    assert code == 0, err
    summary = json.loads(out)
    assert summary["passive_base_joints"] == ["x_b"]
    code, out, _ = run_cli(["simulate", "--horizon", "0.2", "--json"], capsys)
    assert json.loads(out)["passive_base_joints"] == []


def test_null_space_damping_under_dls_leaves_the_tip_acceleration_on_an_actuated_base():
    """The same rule on an actuated base: (I - J+ J) from the exact J+, not from the DLS one."""
    import pinocchio

    from oscarm.runtime.reference_loop import controller

    description = load_description(PLANAR3R)
    model = oscarm.compile_model(PLANAR3R, parametric=True)
    p = description.params.vector()
    pin = description.pinocchio_model()
    data = pin.createData()
    q, v = np.array([0.0, 0.4, 0.05, 0.02]), np.array([0.3, 0.2, -0.1, 0.4])
    K, D = model.K(p=p), model.D(p=p)
    H0 = model.tip(q, p=p)
    tips = []
    for kn in (0.0, 20.0):
        experiment = Experiment(pseudo_inverse="dls", dls_threshold=0.2, null_space_gain=kn).resolve(("x", "y"))
        tau = controller(experiment, model, p, np.array([40.0, 40, 10, 10, 0, 0]), q, v, np.zeros(2), H0, 0.0, H0,
                         passive=())[0]
        qdd = pinocchio.aba(pin, data, q, v, tau - K @ q - D @ v)
        tips.append(model.J(q, p=p) @ qdd)
    np.testing.assert_allclose(tips[1], tips[0], rtol=0, atol=1e-10)


def test_a_start_pose_where_the_coupling_jacobian_loses_rank_is_refused_naming_it(capsys):
    """At theta = (0.5, 0.1) the 2R's own J is regular and, with the base's column, so is the
    actuated base's; but the passive base's J* = J_a - J_p M_pp^-1 M_pa is singular there (its
    smallest singular value, from numeric Pinocchio's M and J, is below 1e-4)."""
    import pinocchio
    from test_bad_input import assert_one_line_error, run_cli

    description = load_description(None)
    model, q = description.pinocchio_model(), np.array([0.0, 0.5, 0.1])
    data = model.createData()
    M = pinocchio.crba(model, data, q)
    M = np.triu(M) + np.triu(M, 1).T
    frame = model.getFrameId(description.params.tip_frame)
    J = pinocchio.computeFrameJacobian(model, data, q, frame, pinocchio.LOCAL_WORLD_ALIGNED)[list(description.task_rows)]
    J_star = J[:, 1:] - np.outer(J[:, 0], M[0, 1:] / M[0, 0])
    assert np.linalg.svd(J_star, compute_uv=False)[-1] < 1e-4 < np.linalg.svd(J[:, 1:], compute_uv=False)[-1]
    args = ["simulate", "--q0", "theta1=0.5,theta2=0.1", "--horizon", "0.01"]
    assert run_cli(args, capsys)[0] == 0  # the actuated base: fine
    assert_one_line_error(*run_cli([*args, "--passive-base"], capsys),
                          "the start pose is singular: J* = J_a - J_p M_pp^-1 M_pa (the passive base's coupling "
                          "Jacobian) has rank 1 < 2 there")
