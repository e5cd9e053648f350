"""The nominal loop's stability: Jury's and Routh's tests against eigenvalues, the sampled loop
against the exact zero-order-hold discretisation and against the simulated kernel."""

from __future__ import annotations

import warnings
from dataclasses import replace

import numpy as np
import pytest
from scipy.signal import cont2discrete
from test_bad_input import assert_one_line_error, run_cli

from oscarm.errors import InvalidValue, OscarmWarning
from oscarm.experiment import Experiment, Gains, routh_stable
from oscarm.stability import (
    cctc_continuous_polynomial,
    cctc_sampled_matrix,
    characteristic_polynomial,
    jury_stable,
    loop_stability,
    routh_hurwitz_stable,
    zn_continuous_matrix,
    zn_sampled_matrix,
)


@pytest.mark.parametrize("degree", range(1, 8))
def test_jury_and_routh_decide_as_the_roots_do(degree):
    """On 3,000 random polynomials per degree (random coefficients, and random real roots in
    [-1.3, 1.3] so that both answers occur), away from the boundary by 1e-6."""
    rng = np.random.default_rng(degree)
    checked = {"jury": [0, 0], "routh": [0, 0]}
    for _ in range(3000):
        c = rng.normal(size=degree + 1) if rng.random() < 0.5 else np.poly(rng.uniform(-1.3, 1.3, degree))
        roots = np.roots(c)
        radius, real = np.abs(roots).max(), roots.real.max()
        if abs(radius - 1) > 1e-6:
            assert jury_stable(c) == (radius < 1), c
            checked["jury"][int(radius < 1)] += 1
        if abs(real) > 1e-6:
            assert routh_hurwitz_stable(c) == (real < 0), c
            checked["routh"][int(real < 0)] += 1
    assert min(min(v) for v in checked.values()) >= 10  # both verdicts were exercised


def test_routh_on_eq_21_is_eq_22():
    rng = np.random.default_rng(3)
    for _ in range(2000):
        kp, kd = rng.uniform(0.1, 100, 2)
        ki = 0.0 if rng.random() < 0.2 else rng.uniform(0, 2 * kp * kd)
        assert routh_hurwitz_stable(cctc_continuous_polynomial(kp, kd, ki)) == bool(routh_stable(kp, kd, ki))


@pytest.mark.parametrize("delay", [False, True])
def test_the_sampled_cctc_matrix_is_the_zero_order_hold_discretisation(delay):
    """scipy's exact ZOH of the double integrator e'' = -u, closed with u_k = Kp e + Kd e' + Ki eps
    (of the previous sample with the delay) and eps_{k+1} = eps_k + T e (the measured e)."""
    T, (kp, kd, ki) = 1e-3, (400.0, 30.0, 900.0)
    Ad, Bd, *_ = cont2discrete((np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[0.0], [-1.0]]), np.eye(2),
                                np.zeros((2, 1))), T, method="zoh")
    if delay:  # x = (e, e', eps, e_prev, e'_prev)
        A = np.zeros((5, 5))
        A[:2, :2] = Ad
        A[:2] += Bd @ np.array([[0, 0, ki, kp, kd]])
        A[2, 2], A[2, 3] = 1.0, T
        A[3, 0] = A[4, 1] = 1.0
    else:  # x = (e, e', eps)
        A = np.zeros((3, 3))
        A[:2, :2] = Ad + Bd @ np.array([[kp, kd]])
        A[:2, 2:] = Bd * ki
        A[2, 2], A[2, 0] = 1.0, T
    np.testing.assert_allclose(cctc_sampled_matrix(kp, kd, ki, T, delay), A, rtol=0, atol=1e-15)
    # Without Ki the integrator is not fed back: its pole at 1 is not the loop's.
    assert cctc_sampled_matrix(kp, kd, 0.0, T, delay).shape == ((4, 4) if delay else (2, 2))


def test_the_zn_matrices_follow_eq_31_and_the_kernels_filter():
    """Continuous: the ZOH of the continuous ZN loop over a tiny T tends to the sampled one (the
    sampled matrix is I + T A_c + O(T^2)); both decide like their eigenvalues."""
    ku, tu, N = 3.43, 2.88, 10.0
    Ac = zn_continuous_matrix(ku, tu, N)
    for T in (1e-4, 1e-5):
        Ad = zn_sampled_matrix(ku, tu, N, T)
        assert np.abs((Ad - np.eye(4)) / T - Ac).max() <= 5 * T * np.abs(Ac @ Ac).max()


def test_kd_2500_at_1_ms_passes_routh_and_fails_jury():
    """The issue's case: Eq. 22 passes; T Kd = 2.5 puts a pole of the sampled loop at -1.5."""
    stability = loop_stability(Experiment(), Gains.of(40.0, 2500.0, 0.0), 2)
    assert bool(routh_stable(40.0, 2500.0, 0.0))
    assert not stability.stable.any()
    np.testing.assert_allclose(stability.radius, 1.5, rtol=1e-4)
    assert loop_stability(Experiment(mode="continuous"), Gains.of(40.0, 2500.0, 0.0), 2).stable.all()


def test_kd_5000_at_1_ms_passes_routh_and_fails_rk4_in_continuous_mode():
    """The continuous loop is simulated by RK4 steps of dt: the fast pole of s^2 + 5000 s + 40
    (closed form -2500 - sqrt(2500^2 - 40)) times dt = 1 ms is -5.0, past RK4's -2.785, and one
    step multiplies its mode by R(-5.0) = 13.7 (R(z) = 1 + z + z^2/2 + z^3/6 + z^4/24 written
    out here); at dt = 0.5 ms it is -2.5 and R = 0.65, and the slow pole's R (just below 1) is
    the largest."""
    poles = -2500.0 + np.array([-1.0, 1.0]) * np.sqrt(2500.0**2 - 40.0)
    for dt, stable in ((1e-3, False), (5e-4, True)):
        z = poles * dt
        R = np.abs(1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24).max()
        verdict = loop_stability(Experiment(mode="continuous", dt=dt), Gains.of(40.0, 5000.0, 0.0), 2)
        assert bool(routh_stable(40.0, 5000.0, 0.0)) and verdict.stable.all() == stable and verdict.stable.any() == stable
        np.testing.assert_allclose(verdict.rk4_growth, R, rtol=1e-9)
    assert loop_stability(Experiment(), Gains.of(40.0, 5000.0, 0.0), 2).rk4_growth is None  # sampled: Jury's


def test_the_rk4_growth_is_the_simulated_growth_in_continuous_mode():
    """The 2R in continuous exact CCTC, Kd = 5000 at dt = 1 ms: refused by name before the run;
    run anyway, |e| grows by the predicted factor per step while the fast mode dominates and the
    error is small, and the run diverges; at dt = 0.5 ms the same gains track."""
    from oscarm.simulation import Simulator

    gains = Gains.of(40.0, 5000.0, 0.0)
    sim = Simulator(Experiment(mode="continuous", horizon=0.05, step=(1e-9, 0.0)))
    growth = sim.stability(gains).rk4_growth[0, 0]
    with pytest.raises(InvalidValue, match=r"design 0 axis x: the continuous loop's fastest pole is beyond RK4's step "
                                           r"at dt = 1 ms: one step multiplies its mode by 13\.7.* \(Routh passes\)"):
        sim.run(gains)
    run = sim.run(gains, allow_unstable=True)
    assert run.metrics["diverged"][0]
    e = np.abs(run.e[0, :, 0])
    window = np.flatnonzero((e[:-1] > 1e-7) & (e[1:] < 1e-3))
    assert window.size >= 2
    np.testing.assert_allclose(e[window + 1] / e[window], growth, rtol=1e-2)
    halved = Simulator(Experiment(mode="continuous", horizon=0.05, step=(1e-9, 0.0), dt=5e-4)).run(gains)
    assert not halved.metrics["diverged"][0]


@pytest.mark.parametrize("kd, diverges", [(1500.0, False), (2500.0, True)])
def test_the_spectral_radius_is_the_simulated_growth(kd, diverges):
    """The 2R in sampled exact CCTC after a 1e-7 m step, undisturbed: Jury's verdict is the
    kernel's, and where the unstable pole (at -1.5: it alternates sign) dominates and the
    error is still small (1e-5 .. 3e-4 m), |e| grows per two samples by the radius squared, to 1 %."""
    from oscarm.simulation import Simulator

    sim = Simulator(Experiment(horizon=0.1, step=(1e-7, 0.0), disturbance="none"))
    gains = Gains.of(40.0, kd, 0.0)
    radius = sim.stability(gains).radius[0, 0]
    assert (radius > 1) == diverges
    if diverges:
        with pytest.raises(InvalidValue, match=r"design 0 axis x: the loop sampled at T = 1 ms is unstable \(Jury\): "
                                               r"spectral radius 1\.5"):
            sim.run(gains)
    run = sim.run(gains, allow_unstable=True)
    assert bool(run.metrics["diverged"][0]) == diverges
    e = np.abs(run.e[0, :, 0])
    if diverges:
        window = np.flatnonzero((e[:-2] > 1e-5) & (e[2:] < 3e-4))
        assert window.size >= 6
        np.testing.assert_allclose(e[window + 2] / e[window], radius**2, rtol=1e-2)
    else:
        assert e.max() <= 1.001 * e[0]  # overdamped (a slow pole near 1): it never grows


def test_an_unstable_zn_setting_is_refused():
    """zn_ku = 3.0 breaks the ZN loop (continuous Routh and sampled Jury agree); the default 3.43
    passes both. Refused by name, it runs when allowed, and grows."""
    from oscarm.simulation import Simulator

    for mode in ("sampled", "continuous"):
        assert not loop_stability(Experiment(controller="zn", zn_ku=3.0, mode=mode), None, 2).stable.any()
        assert loop_stability(Experiment(controller="zn", mode=mode), None, 2).stable.all()
    sim = Simulator(Experiment(controller="zn", zn_ku=3.0, horizon=20.0))
    with pytest.raises(InvalidValue, match=r"\Athe Ziegler-Nichols design axis x: .*spectral radius 1\.0000"):
        sim.run()
    e = np.abs(sim.run(allow_unstable=True).e[0, :, 0])
    assert e[-4000:].max() > e[-12000:-8000].max() > e[-16000:-12000].max()  # growing


def test_simulate_refuses_a_jury_unstable_design_in_one_line_and_runs_it_when_allowed(capsys):
    import json

    flags = ["simulate", "--kp", "40", "--kd", "2500", "--ki", "0", "--horizon", "0.1"]
    code, out, err = run_cli(flags, capsys)
    assert_one_line_error(code, out, err, "design 0 axis x", "Jury", "spectral radius 1.5", "--allow-unstable")
    code, out, err = run_cli([*flags, "--allow-unstable", "--json"], capsys)
    assert code == 0, err
    assert json.loads(out)["diverged"] is True


def test_a_study_skips_and_flags_jury_unstable_designs(tmp_path):
    from oscarm.simulation import Simulator
    from oscarm.tuning.study import grid, read_study

    sim = Simulator(Experiment(horizon=0.05))
    grid([40.0], [10.0, 2500.0], [0.0], simulator=sim, out=tmp_path / "study")
    table = read_study(tmp_path / "study").to_pydict()
    assert table["routh_stable"] == [True, True]
    assert table["discrete_stable"] == [True, False]
    assert table["rms_x"][0] > 0 and table["rms_x"][1] is None


def test_a_sweep_flags_jury_unstable_designs_in_its_grey_table(capsys):
    """Kd = 2500 at 1 ms passes Eq. 22 and fails Jury's test: the sweep does not run it, its grey
    table says so per design (discrete_stable, in the JSON of `oscarm sweep` too) and prints
    "unstable" where the others have numbers."""
    import json

    from oscarm.simulation import Simulator
    from oscarm.tuning.sweeps import sweep, table_markdown

    table = sweep("x", simulator=Simulator(Experiment(horizon=0.05)),
                  families={"Kd": ("Kd", (10.0, 20.0, 2500.0), {}), "Kp": ("Kp", (10.0, 20.0), {})})
    designs = table.families["Kd"]
    assert [d.discrete_stable for d in designs] == [True, True, False]
    assert [d.diverged for d in designs] == [False, False, True] and np.isnan(designs[2].x_j)
    assert [d.as_dict()["discrete_stable"] for d in table.families["Kp"]] == [True, True]
    assert "| unstable |" in table_markdown(table)
    code, out, err = run_cli(["sweep", "--json"], capsys)
    assert code == 0, err
    assert all(d["discrete_stable"] is True for ds in json.loads(out)["families"].values() for d in ds)


@pytest.mark.parametrize("kp, kd, ki, T", [(40.0, 10.0, 0.01, 2e-5), (40.0, 10.0, 1e-4, 1e-4), (40.0, 10.0, 0.1, 5e-6)])
def test_poles_crowding_one_are_decided_exactly(kp, kd, ki, T):
    """A small T^3 Ki puts P(1) below the float coefficients' rounding, where Jury's float table
    calls a stable loop unstable; the exact rational rerun (the eigenvalues disagreed) decides."""
    A = cctc_sampled_matrix(kp, kd, ki, T)
    assert not jury_stable(characteristic_polynomial(A))  # the floating-point verdict alone
    stability = loop_stability(Experiment(T=T, dt=T), Gains.of(kp, kd, ki), 2)
    assert stability.stable.all() and (stability.radius < 1).all()


def _rk4_growth(M, K, D, dt, steps=4000):
    """max |state| after ``steps`` RK4 steps of M q'' + D q' + K q = 0 from a unit state."""
    n = len(M)
    A = np.block([[np.zeros((n, n)), np.eye(n)], [-np.linalg.solve(M, K), -np.linalg.solve(M, D)]])
    x = np.ones(2 * n)
    for _ in range(steps):
        k1 = A @ x
        k2 = A @ (x + dt / 2 * k1)
        k3 = A @ (x + dt / 2 * k2)
        k4 = A @ (x + dt * k3)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return float(np.abs(x).max())


def test_rk4_stable_dt_against_closed_forms_and_rk4_itself():
    """A damper alone: RK4's real-axis limit 2.7853 / (d / m); a spring alone: its imaginary-axis
    limit 2 sqrt(2) / omega; no spring or damper: no limit; a coupled 2-DOF plant with both:
    RK4 itself stays bounded 1 % below the bound and grows 1 % above it."""
    from oscarm.stability import rk4_stable_dt

    assert rk4_stable_dt([[1.4e-4]], [[0.0]], [[2.0]]) == pytest.approx(2.785293563 / (2.0 / 1.4e-4), rel=1e-6)
    assert rk4_stable_dt([[2.0]], [[800.0]], [[0.0]]) == pytest.approx(2 * np.sqrt(2) / 20.0, rel=1e-6)
    assert rk4_stable_dt(np.eye(2), np.zeros((2, 2)), np.zeros((2, 2))) == np.inf
    M = np.array([[3.0, 0.2], [0.2, 0.05]])
    K = np.diag([800.0, 0.0])
    D = np.diag([2.0, 3.0])
    bound = rk4_stable_dt(M, K, D)
    assert _rk4_growth(M, K, D, 0.99 * bound) < 10.0
    assert _rk4_growth(M, K, D, 1.01 * bound) > 1e3
    # The joint to soften: the one the limiting mode moves (the light second one's damper here,
    # the heavy first one's spring once that is stiff enough to be faster).
    from oscarm.stability import rk4_limiting_mode

    at, mode = rk4_limiting_mode(M, K, D)
    assert at == 1 and mode.imag == 0 and mode.real < 0  # a damper's: real
    at, mode = rk4_limiting_mode(np.diag([3.0, 0.05]), np.diag([8e8, 0.0]), D)
    assert at == 0 and abs(mode.imag) == pytest.approx(np.sqrt(8e8 / 3.0), rel=1e-6)  # a spring's: oscillatory
    assert rk4_limiting_mode(np.eye(2), np.zeros((2, 2)), np.zeros((2, 2))) is None


def _damped_elbow(text):
    """The default parameter file with 200 N m s/rad of damping on the 2R's elbow (a mode RK4
    at 1 ms cannot take: bound 0.115 ms)."""
    text = text.replace('x_b = "Cb"\n', 'x_b = "Cb"\ntheta2 = "C2"\n', 1)
    return text + '\n[parameters.C2]\nvalue = 200.0\nunit = "N*m*s/rad"\nkind = "damping"\nsource = "assumption"\n'


def test_a_run_diverging_for_rk4_says_which_dt_the_plant_allows(tmp_path, capsys):
    """200 N m s/rad of damping on the 2R's elbow: RK4 at dt = T = 1 ms diverges, and the CLI
    says the dt the plant allows; at that dt the same run tracks, without the warning."""
    from test_bad_input import write_model

    params = write_model(tmp_path, params_edit=_damped_elbow)
    code, out, err = run_cli(["simulate", "--params", str(params), "--json"], capsys)
    import json

    assert code == 0 and json.loads(out)["diverged"]
    assert err.count("\n") == 1 and "oscarm: warning: dt = 0.001 s is beyond the 0.000115 s RK4 allows" in err
    assert "mostly theta2's" in err and ("less damping on theta2 (below about 21 N m s/rad for this dt; a [dampers] "
                                         "entry for it replaces the URDF's), to confirm") in err
    import re

    # The damping it names is one RK4 at dt takes.
    from oscarm.simulation import Simulator

    target = float(re.search(r"below about (\S+) N m s/rad", err).group(1))
    (tmp_path / "softer").mkdir()
    softer = write_model(tmp_path / "softer", params_edit=lambda t: _damped_elbow(t).replace("value = 200.0",
                                                                                             f"value = {target}"))
    sim = Simulator(params=str(softer))
    assert sim.loop.rk4_dt_bound(p=sim.p_plant) > 1e-3
    # The step it names is one the experiment accepts (T a multiple of it), and the run tracks there.

    k, suggested = re.search(r"rerun with dt = T/(\d+) = (\S+) s", err).groups()
    assert int(k) == 10 and float(suggested) * 10 == pytest.approx(1e-3, rel=1e-12)
    code, out, err = run_cli(["simulate", "--params", str(params), "--json", "--dt", suggested], capsys)
    assert code == 0 and not json.loads(out)["diverged"] and "RK4" not in err
    # A sampled sweep is told by its first run (its designs all diverge here: Jury passes them, the
    # loop is not what is unstable), and then stops in one line.
    code, out, err = run_cli(["sweep", "--params", str(params)], capsys)
    assert code == 2 and err.splitlines()[0].startswith("oscarm: warning: dt = 0.001 s is beyond the 0.000115 s")
    assert err.splitlines()[1] == ("oscarm: error: family 'Kp' on x: every design diverged, the first at t = 0.133 s "
                                   "(base_bound:x_b)")
    # The bound at the start pose, by default, is the one at the pose given.
    from oscarm.simulation import Simulator

    sim = Simulator(params=str(params))
    assert sim.loop.rk4_dt_bound(experiment=sim.experiment) == pytest.approx(1.15e-4, rel=0.01)
    # The run itself says it, so every verb and the API do: here from Python, and from tune.
    with pytest.warns(OscarmWarning, match=r"dt = 0.001 s is beyond the 0.000115 s RK4 allows"):
        assert sim.run(Gains.of(40, 10, 0, m=2)).metrics["diverged"].all()
    code, out, err = run_cli(["tune", "--params", str(params), "--axis", "x"], capsys)
    assert "oscarm: warning: dt = 0.001 s is beyond the 0.000115 s RK4 allows" in err
    # In continuous mode the controller cancels the elbow's damper in every RK4 stage: the bound
    # leaves it out, and the run at 1 ms tracks without a word; left to the plant, it counts.
    continuous = Experiment(mode="continuous", horizon=0.5)
    assert sim.loop.rk4_dt_bound(experiment=continuous) == np.inf
    with warnings.catch_warnings():
        warnings.simplefilter("error", OscarmWarning)
        assert not Simulator(continuous, params=str(params)).run().metrics["diverged"].any()
    left = replace(continuous, cancel_damper=False)
    assert sim.loop.rk4_dt_bound(experiment=left) == pytest.approx(1.15e-4, rel=0.01)
    with pytest.warns(OscarmWarning, match=r"dt = 0.001 s is beyond the 0.000115 s RK4 allows .* mostly theta2's"):
        assert Simulator(left, params=str(params)).run().metrics["diverged"].all()


@pytest.mark.slow
def test_a_hint_from_dask_workers_is_said_once_by_the_client(tmp_path, capsys):
    """A grid on two Dask worker processes, one design a chunk, every design diverging for RK4:
    the client says the hint once, as its own one-line warning, and not at all with --quiet."""
    from test_bad_input import write_model

    params = write_model(tmp_path, params_edit=_damped_elbow)
    argv = ["grid", "--params", str(params), "--kp", "20:40:2", "--kd", "5:10:2", "--ki", "0:1:2", "--axis", "x",
            "--workers", "2", "--chunk", "1"]
    code, out, err = run_cli([*argv, "--out", str(tmp_path / "said")], capsys)
    assert code == 0, err
    said = [line for line in err.splitlines() if "RK4 allows" in line]
    assert len(said) == 1 and said[0].startswith("oscarm: warning: dt = 0.001 s is beyond the 0.000115 s"), err
    code, out, err = run_cli([*argv, "--out", str(tmp_path / "quiet"), "--quiet"], capsys)
    assert code == 0 and "RK4" not in err


def test_a_run_diverging_for_its_gains_gets_no_rk4_hint():
    """Gains that violate Routh's condition (Ki > Kp Kd) diverge at a dt RK4 handles for the plant:
    no word about dt then (the hint would send the user the wrong way)."""
    import warnings

    from oscarm.simulation import Simulator

    sim = Simulator()
    assert sim.experiment.dt < sim.loop.rk4_dt_bound(experiment=sim.experiment)
    with warnings.catch_warnings():
        warnings.simplefilter("error", OscarmWarning)
        result = sim.run(Gains.of(40, 10, 4000, m=2), allow_unstable=True)
    assert result.metrics["diverged"].all()


def test_a_redundant_arm_drifting_into_a_joint_limit_is_told_to_damp_its_self_motion(tmp_path):
    """The planar 3R (three arm joints for x, y) with theta3 held to +-0.02 rad: with
    null_space_gain = 0 the self-motion Eq. 19 leaves undamped drifts into that limit (at
    ~1.7 s) and the run says which setting damps it; with the gain it names, the same run
    holds theta3 well inside the limit and says nothing."""
    import shutil
    import warnings
    from pathlib import Path

    from oscarm.simulation import Simulator

    fixtures = Path(__file__).parent / "fixtures"
    for name in ("planar3r.toml", "planar3r.urdf.xacro"):
        shutil.copy(fixtures / name, tmp_path / name)
    xacro = tmp_path / "planar3r.urdf.xacro"
    text = xacro.read_text()
    theta3 = text.index('<joint name="theta3"')
    xacro.write_text(text[:theta3] + text[theta3:].replace('lower="-3.2" upper="3.2"', 'lower="-0.02" upper="0.02"', 1))
    params = tmp_path / "planar3r.toml"
    with pytest.warns(OscarmWarning, match=r"theta3 left its limits on a redundant arm \(3 arm joints for 2 task axes\) "
                                           r"with null_space_gain = 0.*rerun with null_space_gain = 10") as caught:
        drifting = Simulator(Experiment(), params).run(Gains.of(40.0, 10.0, 0.0, m=2))
    assert {w.filename for w in caught} == {__file__}  # the user's line, not the library's
    assert drifting.metrics["diverged_reason"][0] == "joint_limit:theta3"
    with warnings.catch_warnings():
        warnings.simplefilter("error", OscarmWarning)
        damped = Simulator(Experiment(null_space_gain=10.0), params).run(Gains.of(40.0, 10.0, 0.0, m=2))
    assert not damped.metrics["diverged"][0]
    assert np.abs(damped.q[0, :, damped.joint_names.index("theta3")]).max() < 0.5 * 0.02
