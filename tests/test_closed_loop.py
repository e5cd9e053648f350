"""The compiled closed loop against closed forms, an adaptive integrator and independent paths."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm

import oscarm
from oscarm import OscarmError
from oscarm.experiment import Experiment, Gains
from oscarm.runtime.reference_loop import controller, simulate_reference
from oscarm.simulation import simulate


@pytest.fixture(scope="module")
def parametric():
    return oscarm.compile_model(parametric=True)


def analytic_error(kp, kd, ki, step, t):
    """e(t) of e'' + Kd e' + Kp e + Ki eps = 0, eps' = e, e(0) = step, e'(0) = 0 (exact)."""
    A = np.array([[0, 1, 0], [0, 0, 1], [-ki, -kp, -kd]], dtype=float)
    return np.array([(expm(A * tk) @ np.array([0.0, step, 0.0]))[1] for tk in t])


GAINS = Gains.of([40.0, 30.0], [10.0, 12.0], [5.0, 20.0])


def test_continuous_cctc_matches_the_closed_form():
    """Exact CCTC makes every axis a linear PID loop; RK4 at dt = 1 ms tracks it to 1e-9 of the step."""
    experiment = Experiment(mode="continuous")
    result = simulate(experiment, GAINS)
    for a in range(2):
        exact = analytic_error(GAINS.Kp[0, a], GAINS.Kd[0, a], GAINS.Ki[0, a], result.experiment.step[a], result.t)
        assert np.max(np.abs(result.e[0, :, a] - exact)) <= 1e-9 * abs(result.experiment.step[a])


@pytest.mark.parametrize("T", [1e-3, 5e-4])
def test_sampled_cctc_is_within_order_T_of_the_closed_form(T):
    """A zero-order hold over T perturbs the loop by O(T).

    Tolerance: max |e - e_exact| <= 3 (1/s) * T * |step|, i.e. 0.3 % of the step at T = 1 ms
    (measured: 2.0 T |step| for these gains, halving with T).
    """
    experiment = Experiment(T=T, dt=T)
    result = simulate(experiment, GAINS)
    for a in range(2):
        exact = analytic_error(GAINS.Kp[0, a], GAINS.Kd[0, a], GAINS.Ki[0, a], result.experiment.step[a], result.t)
        deviation = np.max(np.abs(result.e[0, :, a] - exact)) / abs(result.experiment.step[a])
        assert deviation <= 3.0 * T


def test_routh_condition_is_enforced_and_its_violation_grows():
    unstable = Gains.of(40.0, 10.0, 600.0)  # ki = 1.5 kd kp
    assert not unstable.routh_stable().any()
    with pytest.raises(OscarmError, match="Routh condition"):
        simulate(Experiment(), unstable)
    experiment = Experiment(mode="continuous", horizon=6.0, step=(0.001, 0.001))
    result = simulate(experiment, unstable, allow_unstable=True)
    e = np.abs(result.e[0, :, 0])
    t = result.t
    early = e[(t >= 1) & (t < 2)].max()
    late = e[(t >= 5) & (t < 6)].max()
    assert late > 5 * early
    stable = simulate(experiment, Gains.of(40.0, 10.0, 200.0))
    es = np.abs(stable.e[0, :, 0])
    assert es[(t >= 5)].max() < es[(t >= 1) & (t < 2)].max()


def test_rk4_converges_with_order_four(parametric):
    """Continuous mode against DOP853 (rtol = atol = 1e-13) on the same closed loop."""
    base_experiment = dict(mode="continuous", horizon=0.4, T=4e-3, initial_base_velocity=0.3, disturbance="sine",
                           disturbance_amplitude=2.0, disturbance_frequency=3.0)
    gains = Gains.of(40.0, 10.0, 5.0)
    ref = simulate(Experiment(dt=4e-3, **base_experiment), gains)
    p = parametric.default_parameters
    H0 = ref.H0[0]
    exp0 = ref.experiment  # resolved: the step of each task axis filled in
    from oscarm.runtime.reference_loop import base_force

    K, D = parametric.K(p=p), parametric.D(p=p)

    def rhs(t, z):
        q, v = z[:3], z[3:6]
        tau, e, dyf = controller(exp0, parametric, p, ref.gains[0], q, v, z[6:8], z[8:10], t, H0, passive=())
        force = tau - K @ q - D @ v + np.array([1.0, 0, 0]) * base_force(exp0, t)
        return np.concatenate([v, parametric.aba(q, v, force, p=p), e, dyf])

    z0 = np.concatenate([ref.q[0, 0], ref.v[0, 0], np.zeros(2), H0])
    sol = solve_ivp(rhs, (0, 0.4), z0, method="DOP853", rtol=1e-13, atol=1e-13)
    exact = sol.y[:6, -1]
    errors = []
    for dt in (4e-3, 2e-3, 1e-3, 5e-4):
        r = simulate(Experiment(dt=dt, **base_experiment), gains)
        errors.append(np.max(np.abs(np.concatenate([r.q[0, -1], r.v[0, -1]]) - exact)))
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all((orders > 3.6) & (orders < 4.4)), (errors, orders)


@pytest.mark.parametrize("path", ["fast", "reference", "scalar"])
def test_batch_equals_one_design_at_a_time_bit_for_bit(path):
    """11 designs: a full block of 8 lanes and three left over, against each design alone."""
    from oscarm.simulation import Simulator

    experiment = Experiment(horizon=0.5, disturbance="impulse", disturbance_time=0.1)
    rng = np.random.default_rng(5)
    gains = Gains.of(rng.uniform(10, 50, (11, 2)), rng.uniform(5, 30, (11, 2)), rng.uniform(0, 5, (11, 2)))
    sim = Simulator(experiment, reference_path=path == "reference")
    batch = sim.run(gains, path=path)
    for i in range(gains.n):
        single = sim.run(Gains(gains.Kp[i:i + 1], gains.Kd[i:i + 1], gains.Ki[i:i + 1]), path=path)
        for name in ("H", "e", "q", "v", "tau", "base"):
            np.testing.assert_array_equal(getattr(batch, name)[i], getattr(single, name)[0])
        for name, values in batch.metrics.items():
            np.testing.assert_array_equal(values[i], single.metrics[name][0])
    metrics_only = sim.run(gains, store_trajectories=False, path=path)
    assert metrics_only.H is None
    for name, values in batch.metrics.items():
        np.testing.assert_array_equal(values, metrics_only.metrics[name])


@pytest.mark.parametrize("mode", ["sampled", "continuous"])
def test_vector_and_scalar_emitted_code_agree_bit_for_bit(mode):
    """The emitter fuses multiply-adds itself (the compiler may not), so the 8-lane code and
    the one-lane code round identically: a design gives the same bits in a full block of the
    fast path, in its one-at-a-time remainder and on the scalar path (19 designs: two blocks
    and three left over)."""
    from oscarm.simulation import Simulator

    sim = Simulator(Experiment(mode=mode, horizon=0.5, reference="circle", disturbance="sine"))
    rng = np.random.default_rng(6)
    gains = Gains.of(rng.uniform(10, 50, (19, 2)), rng.uniform(5, 30, (19, 2)), rng.uniform(0, 5, (19, 2)))
    fast, scalar = sim.run(gains, path="fast"), sim.run(gains, path="scalar")
    for name in ("H", "e", "q", "v", "tau", "base"):
        np.testing.assert_array_equal(getattr(fast, name), getattr(scalar, name), err_msg=name)
    shifted = sim.run(Gains(gains.Kp[3:], gains.Kd[3:], gains.Ki[3:]), path="fast")  # other designs in the blocks
    np.testing.assert_array_equal(shifted.q, fast.q[3:])


@pytest.mark.parametrize("name", ["cctc-sampled-step", "cctc-continuous-step", "cctc-continuous-quintic", "zn-continuous",
                                  "dls-circle-nullspace-impulse", "acctc-sine", "dynamic-continuous-substeps",
                                  "no-cancellation-limits", "realism"])
def test_emitted_paths_equal_casadi_generated_reference_path(name):
    """Our emitter's step (inline sin/cos, hoisted invariants, shared reciprocals), vectorised
    (fast) and scalar, against CasADi's generated step, over 1 s: to 1e-12 of each signal's scale."""
    from oscarm.simulation import Simulator

    options = dict(CONFIGURATIONS, realism=dict(noise_std=1e-5, quantization=1e-4, delay=True),
                   **{"cctc-continuous-step": dict(mode="continuous")})[name]
    sim = Simulator(Experiment(horizon=1.0, **options), reference_path=True)
    rng = np.random.default_rng(9)
    gains = Gains.of(rng.uniform(10, 50, (10, 2)), rng.uniform(5, 30, (10, 2)), rng.uniform(0, 5, (10, 2)))
    reference = sim.run(gains, path="reference")
    for path in ("fast", "scalar"):
        emitted = sim.run(gains, path=path)
        for key in ("H", "e", "q", "v", "tau", "base"):
            a, b = getattr(emitted, key), getattr(reference, key)
            assert np.max(np.abs(a - b)) <= 1e-12 * max(1.0, np.abs(b).max()), (path, key)
        for key, values in reference.metrics.items():
            if values.dtype.kind == "U":  # the divergence reasons: names, equal or not
                np.testing.assert_array_equal(emitted.metrics[key], values, err_msg=f"{path} {key}")
                continue
            np.testing.assert_allclose(emitted.metrics[key], values, rtol=1e-10, atol=1e-13, err_msg=f"{path} {key}")


def test_paths_agree_on_the_error_absolutely_where_relative_rms_would_not():
    """Circle and dynamically consistent J+: the tracking error is tiny (exact CCTC tracks the
    circle to rounding), so its RMS differs between paths by ~1e-9 relative while the error
    trajectories agree to 1e-12 of the task's scale, max(|step|, radius): the comparison the
    README states, absolute on e and on its RMS."""
    from oscarm.simulation import Simulator

    sim = Simulator(Experiment(reference="circle", pseudo_inverse="dynamic", horizon=1.0), reference_path=True)
    rng = np.random.default_rng(11)
    gains = Gains.of(rng.uniform(10, 50, (9, 2)), rng.uniform(5, 30, (9, 2)), rng.uniform(0, 5, (9, 2)))
    reference = sim.run(gains, path="reference")
    scale = max(np.abs(sim.experiment.step).max(), sim.experiment.circle_radius)
    for path in ("fast", "scalar"):
        emitted = sim.run(gains, path=path)
        assert np.max(np.abs(emitted.e - reference.e)) <= 1e-12 * scale, path
        assert np.max(np.abs(emitted.metrics["rms"] - reference.metrics["rms"])) <= 1e-12 * scale, path


def test_the_base_beyond_its_urdf_travel_is_a_flagged_divergence():
    """base_bound is measured from equilibrium; the base joint's own URDF limits (+-0.5 m here)
    bound it too: pushed at 20 m/s with base_bound out of the way, the run is flagged at the
    first sample beyond the limit."""
    result = simulate(Experiment(horizon=0.5, base_bound=10.0, initial_base_velocity=20.0))
    summary = result.summary()
    assert summary["diverged"] and summary["diverged_reason"] == "joint_limit:x_b"
    base = result.joint_names.index("x_b")
    at = int(round(summary["diverged_at"] / result.experiment.T))
    assert 0 < at < result.experiment.n_samples
    assert np.all(np.abs(result.q[0, :at, base]) <= 0.5)  # within the travel until then


def test_compiled_loop_equals_casadi_generated_mapaccum(tmp_path):
    """Our driver (loop in C over CasADi's step) against CasADi's own generated mapaccum loop."""
    experiment = Experiment(horizon=0.1)
    gains = Gains.of(40.0, 10.0, 3.0)
    result = simulate(experiment, gains)
    folder = Path(result.provenance["kernel"])
    step = ca.Function.deserialize(json.loads((folder / "functions.json").read_text())["step"])
    N = experiment.n_samples
    sim = step.mapaccum("sim", N + 1)
    cg = ca.CodeGenerator("sim.c")
    cg.add(sim)
    cg.generate(str(tmp_path) + "/")
    subprocess.run(["cc", "-O2", "-fPIC", "-shared", "-o", "sim.so", "sim.c", "-lm"], cwd=tmp_path, check=True)
    sim_c = ca.external("sim", str(tmp_path / "sim.so"))
    kernel_inputs = _kernel_inputs(result, experiment)
    s0 = np.concatenate([result.q[0, 0], result.v[0, 0], np.zeros(2), kernel_inputs["H0_ctrl"]])
    t = result.t[None, :]
    out = sim_c(s0, t, np.zeros(6), np.zeros(0), result.gains[0], kernel_inputs["p"], kernel_inputs["p"],
                kernel_inputs["ref"], kernel_inputs["cfg"], experiment.T)  # no streamed excitation: exc is empty
    obs = np.array(out[1]).T  # (N + 1, nobs)
    ours = np.concatenate([result.H[0], result.Hd[0], result.e[0], result.tau[0]], axis=1)
    ref = obs[:, :ours.shape[1]]
    assert np.max(np.abs(ours - ref)) <= 1e-12 * max(1.0, np.abs(ref).max())


def _kernel_inputs(result, experiment):
    from oscarm.manifest import CFG

    p = np.array(list(result.provenance["parameters"].values()))
    values = {name: getattr(experiment, name, 0.0) for name in CFG}
    values["x_eq"] = result.x_eq[0]
    ref = np.concatenate([result.H0[0], result.experiment.step,
                          [experiment.move_time, experiment.circle_radius, experiment.circle_period]])
    nq = result.q.shape[-1]
    cfg = np.concatenate([np.broadcast_to(np.asarray(values[n], float), (nq if n == "torque_limit" else 1,)) for n in CFG])
    return {"p": p, "cfg": cfg, "ref": ref, "H0_ctrl": result.H0[0]}


CONFIGURATIONS = {
    "cctc-sampled-step": dict(),
    "cctc-continuous-quintic": dict(mode="continuous", reference="quintic", move_time=0.15),
    "zn-sampled-step": dict(controller="zn"),
    "zn-continuous": dict(controller="zn", mode="continuous"),
    "dls-circle-nullspace-impulse": dict(reference="circle", pseudo_inverse="dls", null_space_gain=5.0,
                                         disturbance="impulse", disturbance_time=0.05),
    "acctc-sine": dict(model_error={"m2": 1.2, "a1": 0.95, "Kb": 0.9}, disturbance="sine"),
    "dynamic-continuous-substeps": dict(pseudo_inverse="dynamic", mode="continuous", dt=5e-4, initial_base_velocity=0.1),
    "no-cancellation-limits": dict(cancel_spring=False, cancel_damper=False, torque_limit=20.0),
}


#: The measurement realism options (sampled mode), alone and together.
REALISM = {
    "noise": dict(noise_std=1e-4, noise_seed=5),
    "quantized": dict(quantization=2 * np.pi / 4096),
    "delayed-zn": dict(controller="zn", delay=True),
    "noise-quantized-delayed-limited": dict(noise_std=1e-5, noise_seed=8, quantization=1e-4, delay=True, torque_limit=8.0),
}


@pytest.mark.parametrize("name", list(CONFIGURATIONS) + list(REALISM))
def test_python_reference_loop_equals_the_compiled_loop(name, parametric):
    """The plain Python loop (runtime/reference_loop.py) and the compiled loop, to 1e-12. The
    noise is drawn by the recipe the Simulator documents: noise_std times standard normals from
    numpy's default_rng(noise_seed), one row of 2 nq per sample."""
    experiment = Experiment(horizon=0.2, **dict(CONFIGURATIONS, **REALISM)[name])
    result = simulate(experiment, Gains.of(40.0, 10.0, 3.0))
    p = np.array(list(result.provenance["parameters"].values()))
    p_ctrl = p * np.array([experiment.model_error.get(n, 1.0) for n in parametric.parameter_names])
    q0, v0 = result.q[0, 0], result.v[0, 0]
    s0 = np.concatenate([q0, v0, np.zeros(2), parametric.tip(q0, p=p_ctrl)] + ([q0, v0] if experiment.delay else []))
    noise = None
    if experiment.noise_std > 0:
        rng = np.random.default_rng(experiment.noise_seed)
        noise = experiment.noise_std * rng.standard_normal((experiment.n_samples + 1, 2 * len(q0)))
    states, obs = simulate_reference(experiment, result.gains[0], parametric, p, p_ctrl, s0, result.H0[0], result.x_eq[0], 0,
                                     noise)
    ours = np.concatenate([result.q[0], result.v[0]], axis=1)
    assert np.max(np.abs(states[:, :6] - ours)) <= 1e-12 * max(1, np.abs(ours).max())
    for key in ("H", "e", "tau", "base"):
        reference = obs[key]
        mine = getattr(result, key)[0]
        assert np.max(np.abs(reference - mine)) <= 1e-12 * max(1, np.abs(reference).max()), key


def test_acctc_without_error_is_cctc():
    experiment = Experiment(horizon=0.5)
    cctc = simulate(experiment)
    unit = simulate(Experiment(horizon=0.5, model_error={"m1": 1.0, "a2": 1.0, "Kb": 1.0}))
    np.testing.assert_array_equal(cctc.e, unit.e)
    corrected = simulate(Experiment(horizon=0.5, estimate="paper-corrected"))
    assert np.max(np.abs(corrected.e - cctc.e)) <= 1e-12
    assert np.max(np.abs(corrected.q - cctc.q)) <= 1e-12
    printed = simulate(Experiment(horizon=0.5, estimate="paper-printed"))
    assert np.max(np.abs(printed.e - cctc.e)) > 1e-4


def test_self_motion_persists_without_and_decays_with_null_space_damping():
    """Eq. 19 cancels K x and leaves the null space of J undamped (see the README).

    After an initial base velocity the tip returns and holds, while the velocity's null-space
    component ||(I - J+ J) xdot|| keeps going with K_n = 0 and dies out with K_n > 0.
    """
    model = oscarm.compile_model()
    hold = dict(step=(0.0, 0.0), initial_base_velocity=0.2, horizon=2.0)

    def self_motion(r, k):
        q, v = r.q[0, k], r.v[0, k]
        J = model.J(q)
        return np.linalg.norm((np.eye(3) - J.T @ np.linalg.solve(J @ J.T, J)) @ v)

    free = simulate(Experiment(**hold))
    damped = simulate(Experiment(null_space_gain=20.0, **hold))
    for r in (free, damped):
        assert np.max(np.abs(r.e[0, r.t >= 1.0])) < 1e-3  # the tip holds
    assert self_motion(free, -1) > 0.5 * self_motion(free, 0)
    assert self_motion(damped, -1) < 0.05 * self_motion(damped, 0)
    # Undamped, the robot does not return to its initial configuration.
    assert abs(free.q[0, -1, 1] - np.pi / 4) > 10 * abs(damped.q[0, -1, 1] - damped.q[0, 0, 1]) or \
        abs(free.base[0, -1]) > 5 * abs(damped.base[0, -1])


def test_divergence_is_flagged_and_does_not_stop_the_batch():
    experiment = Experiment(mode="continuous", horizon=10.0, step=(0.01, 0.01))
    gains = Gains.of([[40, 40], [40, 40]], [[10, 10], [10, 10]], [[0, 0], [900, 900]])
    result = simulate(experiment, gains, allow_unstable=True, store_trajectories=False)
    assert not result.metrics["diverged"][0]
    assert result.metrics["diverged"][1]
    assert 0 < result.metrics["diverged_at"][1] < 10.0
    summary = result.summary(1)
    assert summary["diverged"] is True and summary["x"]["rms"] is None
    assert json.dumps(summary)  # no NaN reaches JSON
    assert result.summary(0)["diverged_reason"] is None and result.metrics["diverged_reason"][0] == ""
    assert summary["diverged_reason"] in ("nan", "base_bound:x_b", "joint_limit:theta1", "joint_limit:theta2")


@pytest.mark.parametrize("path", ["fast", "scalar", "reference"])
def test_why_a_design_diverged(path, tmp_path):
    """The base beyond its bound, and a joint beyond its URDF limits, each named, on every path."""
    from test_bad_input import XACRO, write_model

    pushed = simulate(Experiment(disturbance="impulse", disturbance_amplitude=50.0, base_bound=0.001))
    assert pushed.summary()["diverged_reason"] == "base_bound:x_b"
    assert np.all(np.abs(pushed.base[0][pushed.t < pushed.summary()["diverged_at"]]) <= 0.001)
    text = XACRO.read_text()
    start = text.index('<limit lower="${-pi}" upper="${pi}"', text.index('<joint name="theta2"'))
    text = text[:start] + '<limit lower="1.55" upper="1.60"' + text[start + len('<limit lower="${-pi}" upper="${pi}"'):]
    from oscarm.simulation import Simulator

    result = Simulator(Experiment(), write_model(tmp_path, text), reference_path=path == "reference").run(path=path)
    assert result.summary()["diverged_reason"] == "joint_limit:theta2"
    before = result.t < result.summary()["diverged_at"]
    theta2 = result.q[0, before, 2]
    assert np.all((1.55 <= theta2) & (theta2 <= 1.60))
    assert min(theta2.min() - 1.55, 1.60 - theta2.max()) < 1e-3  # it was on its way out


def test_metrics_against_numpy_on_the_trajectory():
    r = simulate(Experiment(horizon=2.0), Gains.of(30.0, 8.0, 1.0))
    e = r.e[0, 1:]
    np.testing.assert_allclose(r.metrics["rms"][0], np.sqrt(np.mean(e**2, axis=0)), rtol=1e-12)
    step = np.array(r.experiment.step)
    N = len(e)
    tail = e[N - N // 10:]
    np.testing.assert_allclose(r.metrics["steady_state_error"][0], np.mean(np.abs(tail), axis=0), rtol=1e-12)
    progress = (r.H[0, 1:] - r.H0[0]) / step
    np.testing.assert_allclose(r.metrics["overshoot"][0], np.maximum(progress.max(axis=0) - 1, 0), rtol=1e-12)
    for a in range(2):
        outside = np.flatnonzero(np.abs(e[:, a]) > 0.02 * abs(step[a]))
        assert r.metrics["settling_time"][0, a] == pytest.approx((outside[-1] + 2) * r.experiment.T)
    np.testing.assert_allclose(r.metrics["base_rms"][0], np.sqrt(np.mean(r.base[0, 1:] ** 2)), rtol=1e-12)
    np.testing.assert_allclose(r.metrics["effort_rms"][0], np.sqrt(np.mean(r.tau[0, 1:] ** 2, axis=0)), rtol=1e-12)


def test_static_equilibrium_and_initial_state():
    r = simulate(Experiment(horizon=0.01))
    p = r.provenance["parameters"]
    assert r.x_eq[0] == pytest.approx(-(p["Mb"] + p["m1"] + p["m2"]) * p["g"] / p["Kb"], rel=1e-12)
    np.testing.assert_allclose(r.q[0, 0], [r.x_eq[0], np.pi / 4, np.pi / 2], atol=1e-15)
    assert r.base[0, 0] == 0.0


def test_measurement_realism_runs_and_changes_the_result():
    exact = simulate(Experiment(horizon=0.5))
    noisy = simulate(Experiment(horizon=0.5, noise_std=1e-4, noise_seed=3))
    again = simulate(Experiment(horizon=0.5, noise_std=1e-4, noise_seed=3))
    np.testing.assert_array_equal(noisy.e, again.e)  # seeded
    assert np.max(np.abs(noisy.e - exact.e)) > 0
    step = 2 * np.pi / 4096
    quantized = simulate(Experiment(horizon=2.0, quantization=step))
    # The controller regulates the tip it computes from quantised joints: the true tip's
    # steady-state error is bounded by sum_i |dH/dq_i| * step / 2 <= (1 + a1 + 2 a2) step / 2.
    p = quantized.provenance["parameters"]
    assert np.all(quantized.metrics["steady_state_error"][0] <= (1 + p["a1"] + 2 * p["a2"]) * step / 2)
    assert np.max(np.abs(quantized.e[0, :501] - exact.e[0])) > 0
    delayed = simulate(Experiment(horizon=0.5, delay=True))
    assert np.max(np.abs(delayed.e - exact.e)) > 0
    limited = simulate(Experiment(horizon=0.5, torque_limit=5.0))
    assert np.max(np.abs(limited.tau)) <= 5.0


@pytest.mark.parametrize("path", ["fast", "reference", "scalar"])
def test_progress_counts_every_sample_and_changes_nothing(path, monkeypatch):
    """The bar ends at designs x samples, counted by the C driver (13 designs: a short last
    block of lanes; 3,001 samples: counts in 1,024s plus the rest), and two simulations in
    parallel threads count separately."""
    import threading

    import tqdm

    from oscarm.simulation import Simulator

    finals = []

    class Recorder(tqdm.tqdm):
        def close(self):
            if not getattr(self, "recorded", False):  # tqdm closes on exit and again when collected
                self.recorded = True
                finals.append((self.total, self.n))
            super().close()

    monkeypatch.setattr(tqdm, "tqdm", Recorder)
    sim = Simulator(Experiment(horizon=3.0), reference_path=path == "reference")
    rng = np.random.default_rng(2)
    gains = Gains.of(rng.uniform(10, 50, (13, 2)), rng.uniform(5, 30, (13, 2)), 0.0)
    whole = sim.run(gains, store_trajectories=False, path=path)
    shown = sim.run(gains, store_trajectories=False, progress=True, path=path)
    samples = sim.experiment.n_samples + 1
    assert finals == [(13 * samples, 13 * samples)]
    for key, values in whole.metrics.items():
        np.testing.assert_array_equal(values, shown.metrics[key])
    finals.clear()
    threads = [threading.Thread(target=lambda g=g: sim.run(g, store_trajectories=False, progress=True, path=path))
               for g in (gains, Gains.of(40.0, 10.0, 0.0))]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert sorted(finals) == [(samples, samples), (13 * samples, 13 * samples)]


def test_gains_broadcasting():
    assert Gains.of(40, 10, 0).Kp.tolist() == [[40.0, 40.0]]
    assert Gains.of([40, 30], 10, 0).Kp.tolist() == [[40.0, 30.0]]
    assert Gains.of(np.linspace(10, 40, 4)[:, None], 10, 0).Kp[:, 1].tolist() == [10.0, 20.0, 30.0, 40.0]
    g = Gains.of(np.ones((3, 2)), 2.0, [0.5, 1.5])
    assert g.n == 3 and g.Ki.tolist() == [[0.5, 1.5]] * 3
    assert g.routh_stable().all()
    assert not Gains.of(1.0, 1.0, 1.0).routh_stable().any()  # ki = kd kp is marginal, not stable
    with pytest.raises(OscarmError, match="Kp must be a scalar, a vector of 2"):
        Gains.of(np.ones((2, 3)), 1.0, 0.0)


def test_build_without_fused_multiply_add_hardware(tmp_path):
    """The same generated source built for x86-64-v2 (no FMA, no AVX): the emitter's
    multiply-adds and the sin/cos reduction take their portable branches, the vector and
    one-lane code still agree bit for bit, and both stay within 1e-12 of CasADi's step."""
    import ctypes
    import platform
    import subprocess

    from oscarm.simulation import Simulator

    if platform.machine() != "x86_64":
        pytest.skip("x86-64-v2 is an x86-64 target")
    sim = Simulator(Experiment(mode="continuous", horizon=1.0, reference="circle", disturbance="sine"),
                    reference_path=True)
    library = tmp_path / "portable.so"
    subprocess.run(["cc", "-O3", "-march=x86-64-v2", "-fPIC", "-shared", "-std=gnu11", "-fopenmp", "-o", str(library),
                    str(sim.loop.folder / "oscarm_model.c"), "-lm"], check=True)
    lib = ctypes.CDLL(str(library))
    for path, symbol in (("reference", "oscarm_simulate"), ("fast", "oscarm_simulate_fast"),
                         ("scalar", "oscarm_simulate_scalar")):
        driver = getattr(lib, symbol)
        driver.restype = ctypes.c_int
        sim.loop._drivers[path] = driver
    rng = np.random.default_rng(1)
    gains = Gains.of(rng.uniform(10, 50, (11, 2)), rng.uniform(5, 40, (11, 2)), rng.uniform(0, 5, (11, 2)))
    fast, scalar, reference = (sim.run(gains, path=p) for p in ("fast", "scalar", "reference"))
    for key in ("H", "e", "q", "v", "tau", "base"):
        np.testing.assert_array_equal(getattr(fast, key), getattr(scalar, key), err_msg=key)
        a, b = getattr(fast, key), getattr(reference, key)
        assert np.max(np.abs(a - b)) <= 1e-12 * max(1.0, np.abs(b).max()), key


def test_the_two_compilation_units_give_the_library_of_the_whole_source(tmp_path):
    """The kernel's source compiled whole, with the kernel's own compiler flags, runs every
    design bit for bit as the library built from its two units in parallel (fast and scalar
    paths, trajectories and metrics): splitting the build changes no code."""
    import ctypes

    from oscarm.runtime.build import compile_library
    from oscarm.simulation import Simulator

    sim = Simulator(Experiment(mode="sampled", dt=2.5e-4, horizon=0.5, disturbance="impulse", delay=True,
                               noise_std=1e-6))
    manifest = sim.loop.manifest
    assert manifest["build"]["units"] == 2
    assert (sim.loop.folder / "oscarm_model.c").read_text().startswith("#define OSCARM_UNITS 2\n")
    whole = tmp_path / "whole"
    whole.mkdir()
    # The source with its first line commented out compiles as one unit.
    source = (sim.loop.folder / "oscarm_model.c").read_text()
    (whole / "oscarm_model.c").write_text("/* one unit */" + source[source.index("\n"):])
    assert compile_library(whole)["units"] == 1
    lib = ctypes.CDLL(str(whole / "liboscarm_model.so"))
    rng = np.random.default_rng(5)
    gains = Gains.of(rng.uniform(10, 50, (11, 2)), rng.uniform(5, 40, (11, 2)), rng.uniform(0, 5, (11, 2)))
    split = {path: sim.run(gains, path=path) for path in ("fast", "scalar")}
    for path, symbol in (("fast", "oscarm_simulate_fast"), ("scalar", "oscarm_simulate_scalar")):
        driver = getattr(lib, symbol)
        driver.restype = ctypes.c_int
        sim.loop._drivers[path] = driver
    for path, expected in split.items():
        result = sim.run(gains, path=path)
        for key in ("H", "e", "q", "v", "tau", "base"):
            np.testing.assert_array_equal(getattr(result, key), getattr(expected, key), err_msg=f"{path} {key}")
        for key, values in expected.metrics.items():
            np.testing.assert_array_equal(result.metrics[key], values, err_msg=f"{path} {key}")


def test_the_reference_path_is_built_only_when_asked_for():
    """Without reference_path the kernel holds no CasADi code of the step (nor its driver), and
    path="reference" says how to get it; with it, another folder that runs it."""
    from oscarm.errors import InvalidValue
    from oscarm.simulation import Simulator

    experiment = Experiment(horizon=0.2)
    lean, full = Simulator(experiment), Simulator(experiment, reference_path=True)
    assert lean.loop.folder != full.loop.folder
    lean_c, full_c = ((s.loop.folder / "oscarm_model.c").read_text() for s in (lean, full))
    for symbol in ("int oscarm_step(", "int oscarm_substep(", "int oscarm_simulate("):
        assert symbol not in lean_c and symbol in full_c, symbol
    assert set(lean.loop.manifest["closed_loop"]["drivers"]) == {"fast", "scalar"}
    with pytest.raises(InvalidValue, match=r"built without the reference path .*reference_path=True"):
        lean.run(path="reference")
    np.testing.assert_array_equal(lean.run().q, full.run().q)
    assert np.abs(full.run(path="reference").q - full.run().q).max() <= 1e-12
