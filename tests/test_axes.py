"""Any number of task axes: default steps per axis, circles in a chosen plane, damped least
squares for three rows, and --axis NAME[,NAME...]|all on the verbs that pick axes.

The fixture is a spatial 3R arm on a slider with task axes x, y and z (tests/fixtures/spatial3r)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from test_bad_input import assert_one_line_error, run_cli
from test_closed_loop import analytic_error

from oscarm import OscarmError
from oscarm.experiment import DEFAULT_STEP, Experiment, Gains
from oscarm.runtime.reference_loop import simulate_reference
from oscarm.simulation import Simulator

SPATIAL = Path(__file__).parent / "fixtures" / "spatial3r.toml"
GAINS = Gains.of([30.0, 40.0, 55.0], [9.0, 10.0, 12.0], [2.0, 0.0, 4.0], m=3)


@pytest.fixture(scope="module")
def continuous():
    return Simulator(Experiment(mode="continuous"), SPATIAL)


def test_every_axis_gets_its_default_step_and_tracks_the_closed_form(continuous):
    """Exact CCTC makes each of the three axes its own linear PID loop (Eq. 21)."""
    assert continuous.experiment.step == (DEFAULT_STEP["x"], DEFAULT_STEP["y"], DEFAULT_STEP["z"])
    result = continuous.run(GAINS)
    for a in range(3):
        exact = analytic_error(GAINS.Kp[0, a], GAINS.Kd[0, a], GAINS.Ki[0, a], result.experiment.step[a], result.t)
        assert np.max(np.abs(result.e[0, :, a] - exact)) <= 1e-9 * abs(result.experiment.step[a])


def test_a_circle_in_the_plane_named():
    experiment = Experiment(mode="continuous", reference="circle", circle_axes=("x", "z"), horizon=1.0)
    result = Simulator(experiment, SPATIAL).run()
    H0, t = result.H0[0], result.t
    r, w = experiment.circle_radius, 2 * np.pi / experiment.circle_period
    np.testing.assert_allclose(result.Hd[0, :, 0], H0[0] - r + r * np.cos(w * t), rtol=0, atol=1e-15)
    np.testing.assert_allclose(result.Hd[0, :, 2], H0[2] + r * np.sin(w * t), rtol=0, atol=1e-15)
    np.testing.assert_array_equal(result.Hd[0, :, 1], np.full_like(t, H0[1]))  # y holds H0
    assert result.experiment.circle_axes == ("x", "z")
    default_plane = Simulator(Experiment(reference="circle"), SPATIAL)
    assert default_plane.experiment.circle_axes == ("x", "y")


@pytest.mark.parametrize("experiment", [
    Experiment(pseudo_inverse="dls", dls_threshold=1.0, dls_damping=0.3, horizon=0.3),
    Experiment(reference="circle", circle_axes=("z", "y"), horizon=0.3, delay=True),
])
def test_three_rows_equal_the_python_reference_loop(experiment):
    """Damped least squares with three task rows (the geometric-mean threshold, active here)
    and a circle in another plane, against the plain Python loop to 1e-12."""
    sim = Simulator(experiment, SPATIAL)
    result = sim.run(GAINS)
    import oscarm

    model = oscarm.compile_model(SPATIAL, parametric=True)
    p = np.asarray(sim.p_plant)
    s0 = np.concatenate([result.q[0, 0], result.v[0, 0], np.zeros(3), result.H0[0]]
                        + ([result.q[0, 0], result.v[0, 0]] if experiment.delay else []))
    states, obs = simulate_reference(result.experiment, result.gains[0], model, p, p, s0, result.H0[0],
                                     result.x_eq[0], sim.loop.base)
    np.testing.assert_allclose(result.q[0], states[:, :4], rtol=0, atol=1e-12)
    np.testing.assert_allclose(result.e[0], obs["e"], rtol=0, atol=1e-12)


@pytest.mark.parametrize("kwargs, fragment", [
    (dict(reference="circle", circle_axes=("x", "w")), "circle_axes names 'w', which is not a task axis"),
    (dict(step=(0.01, 0.02)), "step needs 3 values"),
])
def test_axis_mistakes_are_refused(kwargs, fragment):
    with pytest.raises(OscarmError, match=fragment):
        Simulator(Experiment(**kwargs), SPATIAL)


def test_sweep_every_axis(capsys):
    """--axis all grades each axis; with exact CCTC each axis's table is the 2R's for its step."""
    code, out, err = run_cli(["sweep", "--params", str(SPATIAL), "--axis", "all", "--json"], capsys)
    assert code == 0, err
    tables = json.loads(out)
    assert set(tables) == {"x", "y", "z"}
    code, out, _ = run_cli(["sweep", "--axis", "y", "--json"], capsys)
    planar_y = json.loads(out)
    for family in ("Kp", "Kd", "Ki"):
        assert tables["y"]["Gamma"][family] == pytest.approx(planar_y["Gamma"][family], rel=1e-3)
        assert tables["z"]["Gamma"][family] == pytest.approx(planar_y["Gamma"][family], rel=1e-3)
    assert tables["x"]["rank"] == {"Kd": 1, "Kp": 2, "Ki": 3}


def test_tune_named_axes(capsys):
    code, out, err = run_cli(["tune", "--params", str(SPATIAL), "--axis", "z,x", "--json"], capsys)
    assert code == 0, err
    data = json.loads(out)
    assert list(data["order"]) == ["z", "x"]
    assert data["final"]["y"] == {"Kp": 50.0, "Kd": 60.0, "Ki": 70.0}  # not tuned: the start gains
    assert [s["axis"] for s in data["steps"]][0] == "z"


@pytest.mark.parametrize("args, fragment", [
    (["tune", "--axis", "both"], "--axis both is for two task axes; this model has 3"),
    (["sweep", "--axis", "x,w"], "unknown axis 'w' (one of x, y, z, or all)"),
    (["sweep", "--axis", "x,x"], "names an axis twice"),
    (["simulate", "--circle-axes", "x,w", "--reference", "circle"], "circle_axes names 'w'"),
])
def test_axis_options_bad_input(args, fragment, capsys):
    assert_one_line_error(*run_cli([*args, "--params", str(SPATIAL)], capsys), fragment)
