"""Chunked studies (oscarm.tuning.study): a design's row depends on its number alone.

References: grid_sweep's one-batch arrays for the grid, one whole-study chunk for any split of
a Monte Carlo, numpy's own generator for the draws, robustness for the Monte Carlo's metrics.
"""

from __future__ import annotations

import numpy as np
import pytest

from oscarm.errors import InvalidValue
from oscarm.experiment import Experiment, Gains
from oscarm.simulation import Simulator
from oscarm.tuning.search import grid_sweep, robustness
from oscarm.tuning.study import GridPlan, MonteCarloPlan, concatenate, gain_values, montecarlo_factors, run_chunk


@pytest.fixture(scope="module")
def sim():
    return Simulator(Experiment(horizon=0.5))


def _split(plan, sim, edges):
    return concatenate([run_chunk(plan, sim, a, b) for a, b in zip(edges[:-1], edges[1:])][::-1])


def test_grid_rows_in_any_chunking_equal_the_one_batch_grid(sim):
    kp, kd, ki = gain_values(10, 60, 3), gain_values(5, 20, 3), gain_values(0, 400, 3)  # ki = 400 breaks Eq. 22 at low gains
    plan = GridPlan(tuple(kp), tuple(kd), tuple(ki), ("x",), tuple(sim.task_axes))
    rows = _split(plan, sim, [0, 7, 8, 20, 27])
    reference = grid_sweep(kp, kd, ki, "x", simulator=sim)
    np.testing.assert_array_equal(rows["design"], np.arange(27))
    P, D, I = np.meshgrid(kp, kd, ki, indexing="ij")  # C order, Ki fastest
    np.testing.assert_array_equal(rows["Kp_x"], P.ravel())
    np.testing.assert_array_equal(rows["Ki_x"], I.ravel())
    np.testing.assert_array_equal(rows["Kp_y"], np.full(27, 40.0))  # the other axis at the defaults
    np.testing.assert_array_equal(rows["routh_stable"], reference.stable.ravel())
    assert not rows["routh_stable"].all() and np.isnan(rows["rms_x"][~rows["routh_stable"]]).all()
    np.testing.assert_array_equal(rows["rms_x"], reference.rms.ravel())  # bit for bit: designs never interact
    np.testing.assert_array_equal(rows["diverged"], reference.diverged.ravel())


def test_montecarlo_rows_do_not_depend_on_the_chunking(sim):
    scaled = tuple(n for n in sim.parameter_names if sim.parameter_kinds[n] in ("mass", "length", "stiffness"))
    plan = MonteCarloPlan(13, 0.1, 4, Gains.of(40.0, 10.0, 0.0), scaled)
    whole = run_chunk(plan, sim, 0, 13)
    parts = _split(plan, sim, [0, 1, 5, 13])
    for name, column in whole.items():
        np.testing.assert_array_equal(parts[name], column, err_msg=name)
    first = np.random.default_rng([4, 0]).uniform(0.9, 1.1, len(scaled))
    np.testing.assert_array_equal([whole[f"f_{n}"][0] for n in scaled], first)
    # robustness draws the same stream: its statistics are those of these rows.
    gains = {a: {"Kp": 40.0, "Kd": 10.0, "Ki": 0.0} for a in sim.task_axes}
    stats = robustness(gains, simulator=sim, spread=0.1, samples=13, seed=4).as_dict()
    assert stats["x"]["mean"] == pytest.approx(np.nanmean(whole["rms_x"]), rel=1e-12)


def test_the_draws_of_design_i_depend_on_i_alone():
    a = montecarlo_factors(7, 0.2, 3, 0, 10)
    b = montecarlo_factors(7, 0.2, 3, 6, 10)
    np.testing.assert_array_equal(a[6:], b)
    assert np.all((a >= 0.8) & (a < 1.2))


@pytest.mark.parametrize("call, fragment", [
    (lambda: gain_values(10, 5, 3), "decreasing"),
    (lambda: gain_values(10, 10, 3), "empty"),
    (lambda: gain_values(0, 10, 3, log=True), "log spacing needs LO > 0"),
    (lambda: gain_values(1, 10, 0), "N must be an integer >= 1"),
    (lambda: MonteCarloPlan(10, 1.0, 0, Gains.of(40, 10, 0)), "spread must be in (0, 1)"),
    (lambda: MonteCarloPlan(10, 0.0, 0, Gains.of(40, 10, 0)), "spread must be in (0, 1)"),
    (lambda: MonteCarloPlan(0, 0.1, 0, Gains.of(40, 10, 0)), "samples must be an integer >= 1"),
    (lambda: GridPlan((1.0,), (1.0,), (), ("x",), ("x", "y")), "no ki values"),
    (lambda: GridPlan((1.0,), (1.0,), (0.0,), ("z",), ("x", "y")), "unknown axis 'z'"),
])
def test_bad_study_input_is_one_line(call, fragment):
    with pytest.raises(InvalidValue) as info:
        call()
    assert fragment in str(info.value) and "\n" not in str(info.value)
