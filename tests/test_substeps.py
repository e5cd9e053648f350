"""RK4 sub-steps per sample (T / dt) are a run-time input, and the bounds of one run.

One kernel serves every dt: the step holds a sample's work and its first RK4 sub-step, the
drivers call the sub-step Function for the others, so a new dt builds nothing. Beyond 64
sub-steps per sample, or stored trajectories beyond min(4 GiB, RAM / 4), a run is refused in
one line unless allowed; a thread count out of range is refused too.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
from test_bad_input import assert_one_line_error, run_cli

import oscarm
from oscarm.errors import InvalidType, InvalidValue
from oscarm.experiment import MAX_SUBSTEPS, Experiment, Gains
from oscarm.runtime import simulation as runtime_simulation
from oscarm.runtime.reference_loop import simulate_reference
from oscarm.simulation import Simulator, simulate

GAINS = Gains.of(40.0, 10.0, 3.0)
#: One kernel per structure; each runs dt = T, T / 2 and T / 4 (the delayed ZN case carries the
#: held measurement through the sub-steps and discretises its filter over T, not dt).
STRUCTURES = {
    "sampled": dict(),
    # The kernel of test_closed_loop's RK4 convergence test: its error at dt = T is visible.
    "continuous": dict(mode="continuous", initial_base_velocity=0.3, disturbance="sine", disturbance_amplitude=2.0,
                       disturbance_frequency=3.0),
    "delayed-zn-noise": dict(controller="zn", delay=True, noise_std=1e-5, noise_seed=4),
}


@pytest.fixture(scope="module")
def parametric():
    return oscarm.compile_model(parametric=True)


def _folders(root) -> list[str]:
    return sorted(p.name for p in root.iterdir() if p.is_dir())


def _python_reference(result, experiment, parametric):
    """The plain Python loop (runtime/reference_loop.py) for design 0 of ``result``."""
    p = np.array(list(result.provenance["parameters"].values()))
    q0, v0 = result.q[0, 0], result.v[0, 0]
    s0 = np.concatenate([q0, v0, np.zeros(2), parametric.tip(q0, p=p)] + ([q0, v0] if experiment.delay else []))
    noise = None
    if experiment.noise_std > 0:
        noise = experiment.noise_std * np.random.default_rng(experiment.noise_seed).standard_normal(
            (experiment.n_samples + 1, 2 * len(q0)))
    return simulate_reference(experiment, result.gains[0], parametric, p, p, s0, result.H0[0], result.x_eq[0], 0, noise)


@pytest.mark.parametrize("name", list(STRUCTURES))
def test_a_new_dt_builds_nothing_and_matches_the_python_loop(name, parametric, generated_dir):
    """dt = T / 2 and T / 4 on the kernel built for dt = T: the same folder, nothing new in the
    generated root; the Python reference loop to 1e-12 (as for dt = T); the fast and scalar
    paths equal bit for bit, CasADi's generated code (reference path) within 1e-12."""
    base = dict(horizon=0.2, T=4e-3, **STRUCTURES[name])  # 50 samples of 4 ms: RK4's error shows
    sim = Simulator(Experiment(dt=4e-3, **base), reference_path=True)
    before = _folders(generated_dir)
    for divisor in (2, 4):
        experiment = Experiment(dt=4e-3 / divisor, **base)
        again = Simulator(experiment, reference_path=True)
        assert again.loop.folder == sim.loop.folder and again.loop.hash == sim.loop.hash
        assert _folders(generated_dir) == before
        result = again.run(GAINS)
        states, obs = _python_reference(result, result.experiment, parametric)
        ours = np.concatenate([result.q[0], result.v[0]], axis=1)
        assert np.max(np.abs(states[:, :6] - ours)) <= 1e-12 * max(1, np.abs(ours).max()), (divisor, "q, v")
        for key in ("H", "e", "tau", "base"):
            reference, mine = obs[key], getattr(result, key)[0]
            assert np.max(np.abs(reference - mine)) <= 1e-12 * max(1, np.abs(reference).max()), (divisor, key)
        # The sub-steps change the result (else this test would prove nothing).
        coarse = sim.run(GAINS)
        assert np.max(np.abs(coarse.q - result.q)) > 1e-10
        rng = np.random.default_rng(divisor)
        designs = Gains.of(rng.uniform(10, 50, (9, 2)), rng.uniform(5, 30, (9, 2)), rng.uniform(0, 3, (9, 2)))
        fast, scalar, casadi = (again.run(designs, path=path) for path in ("fast", "scalar", "reference"))
        for key in ("H", "e", "q", "v", "tau", "base"):
            np.testing.assert_array_equal(getattr(fast, key), getattr(scalar, key), err_msg=key)
            a, b = getattr(fast, key), getattr(casadi, key)
            assert np.max(np.abs(a - b)) <= 1e-12 * max(1.0, np.abs(b).max()), (divisor, key)


def test_more_than_64_substeps_are_refused_unless_allowed():
    assert MAX_SUBSTEPS == 64
    sim = Simulator(Experiment(horizon=0.01))
    many = Experiment(horizon=0.01, dt=1e-3 / 65)
    with pytest.raises(InvalidValue, match=r"T / dt = .* = 65 RK4 sub-steps per sample exceeds 64 .*allow_large=True"):
        sim.with_experiment(many).run(GAINS)
    with pytest.raises(InvalidValue, match="65 RK4 sub-steps"):
        sim.loop.run(GAINS, many, store_trajectories=False)
    allowed = sim.with_experiment(many).run(GAINS, allow_large=True)
    at_bound = sim.with_experiment(Experiment(horizon=0.01, dt=1e-3 / 64)).run(GAINS)
    assert np.all(np.isfinite(allowed.q)) and np.max(np.abs(allowed.q - at_bound.q)) < 1e-9


def test_the_cli_refuses_many_substeps_in_one_line_and_allow_large_runs_them(capsys):
    code, out, err = run_cli(["simulate", "--json", "--horizon", "0.01", "--dt", "1e-5"], capsys)
    assert_one_line_error(code, out, err, "100 RK4 sub-steps per sample exceeds 64", "--allow-large")
    code, out, _ = run_cli(["simulate", "--json", "--horizon", "0.01", "--dt", "1e-5", "--allow-large"], capsys)
    assert code == 0 and '"diverged": false' in out
    # sweep, tune and the studies take no --allow-large: their refusal names what else to change.
    for argv in (["sweep"], ["tune"], ["grid", "--kp", "1:2:2", "--kd", "1:2:2", "--ki", "0:1:2", "--out", "nowhere"]):
        code, out, err = run_cli([*argv, "--horizon", "0.01", "--dt", "1e-5"], capsys)
        assert_one_line_error(code, out, err, "100 RK4 sub-steps per sample exceeds 64", "sweeps and tuning take no more: "
                              "a shorter T, or less damping")
        assert "--allow-large" not in err


def test_stored_trajectories_beyond_the_bound_are_refused_before_any_work():
    ram = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    assert runtime_simulation.MAX_TRAJECTORY_BYTES == min(4 * 1024**3, ram // 4)
    sim = Simulator(Experiment(horizon=0.01))
    # 3e7 samples of (15 observations + 10 states) x 8 bytes: 6 GB, above any bound (<= 4.3 GB).
    long = Experiment(horizon=3e4)
    assert sim.loop.memory_bytes(1, long) == (3 * 10**7 + 1) * 25 * 8
    with pytest.raises(InvalidValue, match=r"1 designs x 30000001 samples needs 6\.0 GB \(bound .* GB, min\(4 GiB, "
                                           r"RAM / 4\)\): keep only the metrics .*allow_large=True "
                                           r"\(oscarm simulate --allow-large\)"):
        sim.with_experiment(long).run(GAINS)
    # Metrics alone are never refused; measurement noise is drawn for every sample: 3e7 x 6 x 8 B.
    assert sim.loop.memory_bytes(1, long, store_trajectories=False) == 0
    noisy = Experiment(horizon=3e4, noise_std=1e-6)
    assert sim.loop.memory_bytes(1, noisy, store_trajectories=False) == (3 * 10**7 + 1) * 6 * 8


def test_run_time_parameters_are_range_checked_like_the_files():
    """p_plant with a negative length (or p_ctrl with a negative mass) is refused, not run."""
    sim = Simulator(Experiment(horizon=0.01))
    if not sim.loop.parametric:
        pytest.skip("a baked kernel takes no parameters")
    p = sim.loop.default_parameters.copy()
    p[sim.loop.parameter_names.index("a1")] = -0.25
    with pytest.raises(InvalidValue, match=r"p_plant\[a1\]: a length must be > 0 \(got -0\.25\)"):
        sim.loop.run(GAINS, sim.experiment, p_plant=p, store_trajectories=False)
    q = sim.loop.default_parameters.copy()
    q[sim.loop.parameter_names.index("m2")] = -1.0
    with pytest.raises(InvalidValue, match=r"p_ctrl\[m2\]: a mass must be > 0"):
        sim.loop.run(GAINS, sim.experiment, p_ctrl=q, store_trajectories=False)
    # A NaN is named by its row and parameter too.
    rows = np.repeat(sim.loop.default_parameters[None, :], 3, axis=0)
    rows[2, sim.loop.parameter_names.index("Kb")] = np.nan
    with pytest.raises(InvalidValue, match=r"p_plant\[2, Kb\] is nan: parameters must be finite"):
        sim.loop.run(GAINS, sim.experiment, p_plant=rows, store_trajectories=False)


@pytest.mark.parametrize("nthreads, error", [(0, InvalidValue), (100000, InvalidValue), (1.5, InvalidType),
                                             (True, InvalidType), ("2", InvalidType)])
def test_thread_counts_out_of_range_are_refused(nthreads, error):
    sim = Simulator(Experiment(horizon=0.01))
    with pytest.raises(error, match="nthreads"):
        sim.run(GAINS, nthreads=nthreads)
    with pytest.raises(error, match="nthreads"):
        sim.loop.run(GAINS, sim.experiment, nthreads=nthreads, store_trajectories=False)
    with pytest.raises(error, match="nthreads"):
        simulate(Experiment(horizon=0.01), GAINS, nthreads=nthreads)
    assert sim.run(GAINS, nthreads=1).metrics["rms"].shape == (1, 2)
