"""Grid sweeps, the differential-evolution baseline and the ACCTC Monte Carlo."""

from __future__ import annotations

import numpy as np
import pytest

from oscarm.errors import InvalidType, InvalidValue
from oscarm.experiment import Experiment, Gains
from oscarm.simulation import Simulator
from oscarm.tuning.search import differential_evolution_gains, grid_sweep, robustness


@pytest.fixture(scope="module")
def sim():
    return Simulator(Experiment())


@pytest.fixture(scope="module")
def grid(sim):
    return grid_sweep(np.geomspace(1, 200, 8), np.geomspace(1, 200, 8), np.geomspace(0.1, 100, 6), simulator=sim)


def test_grid_flags_routh_and_matches_single_runs(grid, sim):
    P, D, I = np.meshgrid(grid.Kp, grid.Kd, grid.Ki, indexing="ij")
    np.testing.assert_array_equal(grid.stable, I < D * P)
    assert np.all(np.isnan(grid.rms[~grid.stable]))
    for idx in [(0, 0, 0), (3, 5, 2), (7, 7, 5)]:
        if not grid.stable[idx]:
            continue
        g = Gains.of([P[idx], 40.0], [D[idx], 10.0], [I[idx], 0.0])
        assert sim.run(g, store_trajectories=False).metrics["rms"][0, 0] == grid.rms[idx]


def test_grid_best_is_the_minimum(grid):
    assert grid.best["rms"] == np.nanmin(grid.rms)
    data = grid.as_dict()
    assert set(data) == {"rms", "settling_time", "stable", "diverged", "Kp", "Kd", "Ki", "best"}
    assert np.array(data["rms"], dtype=float).shape == grid.rms.shape
    with pytest.raises(ValueError):
        grid.rms[0, 0, 0] = 1.0  # read-only


def test_differential_evolution_beats_the_grid(grid, sim):
    result = differential_evolution_gains(simulator=sim, maxiter=15, popsize=10, seed=1)
    assert result.Ki < result.Kd * result.Kp
    assert result.rms <= grid.best["rms"] * 1.001
    check = sim.run(Gains.of([result.Kp, 40.0], [result.Kd, 10.0], [result.Ki, 0.0]), store_trajectories=False)
    assert check.metrics["rms"][0, 0] == pytest.approx(result.rms, rel=1e-12)
    assert set(result.as_dict()) == {"Kp", "Kd", "Ki", "rms", "evaluations", "generations"}


def test_robustness_is_seeded_and_exact_without_spread(sim):
    gains = {"x": {"Kp": 40.0, "Kd": 10.0, "Ki": 0.0}, "y": {"Kp": 40.0, "Kd": 10.0, "Ki": 0.0}}
    a = robustness(gains, simulator=sim, spread=0.05, samples=40, seed=3)
    b = robustness(gains, simulator=sim, spread=0.05, samples=40, seed=3)
    assert a == b
    exact = robustness(gains, simulator=sim, spread=0.0, samples=5)
    nominal = sim.run(store_trajectories=False).metrics["rms"][0]
    assert exact.diverged == 0
    assert exact.stats["x"]["max"] == pytest.approx(nominal[0], rel=1e-12)
    assert a.stats["x"]["mean"] >= exact.stats["x"]["mean"]
    assert set(a.as_dict()) == {"x", "y", "diverged", "samples", "spread", "seed"}
    # The scaled parameters come from the kernel's manifest: every mass, length and stiffness.
    assert set(a.scaled) == {"a1", "a2", "m1", "m2", "Mb", "Kb"}
    # The same design as a Gains of one row (what montecarlo and run take) is the same study.
    assert robustness(Gains.of(40.0, 10.0, 0.0), simulator=sim, spread=0.05, samples=40, seed=3) == a


@pytest.mark.parametrize("gains, error, words", [
    (Gains.of([[40.0, 40.0], [30.0, 30.0]], [[10.0, 10.0], [12.0, 12.0]], 0.0), InvalidValue, "got 2 design"),
    ({"x": {"Kp": 40.0, "Kd": 10.0, "Ki": 0.0}}, InvalidValue, "no Kp for task axis 'y'"),
    ({"x": {"Kp": 40.0, "Kd": 10.0, "Ki": 0.0}, "y": {"Kp": 40.0, "Kd": 10.0}}, InvalidValue, "no Ki for task axis 'y'"),
    ({"x": {"Kp": 4, "Kd": 1, "Ki": 0}, "y": {"Kp": 4, "Kd": 1, "Ki": 0}, "q": {}}, InvalidValue, "'q', which is not"),
    ([40.0, 10.0, 0.0], InvalidType, "a Gains or a mapping"),
    ({"x": {"Kp": 4, "Kd": 1, "Ki": 0, "Kq": 2}, "y": {"Kp": 4, "Kd": 1, "Ki": 0}}, InvalidValue,
     "'Kq' for task axis 'x', which is not a gain"),
])
def test_robustness_refuses_gains_it_cannot_read_in_one_line(sim, gains, error, words):
    with pytest.raises(error, match=words) as info:
        robustness(gains, simulator=sim, samples=2)
    assert "\n" not in str(info.value)
