"""Chunked studies (oscarm.tuning.study): a design's row depends on its number alone.

References: grid_sweep's one-batch arrays for the grid, one whole-study chunk for any split of
a Monte Carlo, numpy's own generator for the draws, robustness for the Monte Carlo's metrics.
"""

from __future__ import annotations

import json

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


def _read(folder):
    from oscarm.tuning.study import read_study

    table = read_study(folder)
    return {name: table[name].to_numpy(zero_copy_only=False) for name in table.column_names}


GRID = ["grid", "--kp", "10:60:3", "--kd", "5:20:3", "--ki", "0:400:3", "--axis", "x", "--horizon", "0.5", "--chunk", "7"]


def test_the_grid_verb_writes_every_row_as_run_chunk_computes_it(sim, tmp_path, capsys):
    import json

    from test_bad_input import run_cli

    out = tmp_path / "grid"
    code, stdout, err = run_cli([*GRID, "--out", str(out), "--json"], capsys)
    assert code == 0, err
    summary = json.loads(stdout)
    assert summary["designs"] == 27 and summary["chunks"] == 4
    # The study's files, and the lock its runs hold (one run at a time writes a study).
    assert sorted(p.name for p in out.iterdir()) == [".study.lock", "_study.json",
                                                     *(f"part-{s:012d}.parquet" for s in (0, 7, 14, 21))]
    rows = _read(out)
    plan = GridPlan(tuple(gain_values(10, 60, 3)), tuple(gain_values(5, 20, 3)), tuple(gain_values(0, 400, 3)), ("x",),
                    tuple(sim.task_axes))
    expected = run_chunk(plan, sim, 0, 27)
    for name, column in expected.items():
        if name == "diverged_reason":
            assert [r or "" for r in rows[name]] == list(column)
        else:
            np.testing.assert_array_equal(rows[name], column, err_msg=name)  # NaN stored as null, read back as NaN
    best = int(np.nanargmin(expected["rms_x"]))
    assert summary["best"]["design"] == best and summary["best"]["rms"] == expected["rms_x"][best]
    assert summary["best"]["rms_unit"] == "m"


def test_resume_computes_only_the_missing_parts_and_force_only_removes_the_studys_files(tmp_path, capsys):
    from test_bad_input import assert_one_line_error, run_cli

    out = tmp_path / "grid"
    code, first, _ = run_cli([*GRID, "--out", str(out), "--json"], capsys)
    assert code == 0
    before = _read(out)
    kept = out / "part-000000000007.parquet"
    stamp = kept.stat().st_mtime_ns
    (out / "part-000000000014.parquet").unlink()
    assert_one_line_error(*run_cli([*GRID, "--out", str(out)], capsys), "is not empty", "--resume", "--force")
    code, resumed, _ = run_cli([*GRID, "--out", str(out), "--resume", "--json"], capsys)
    assert code == 0
    assert kept.stat().st_mtime_ns == stamp  # not recomputed
    # The summary covers the kept parts too (read back one at a time), not only the one computed now.
    first, resumed = json.loads(first), json.loads(resumed)
    assert {k: resumed[k] for k in ("designs", "chunks", "diverged", "best")} == \
        {k: first[k] for k in ("designs", "chunks", "diverged", "best")}
    assert resumed["designs"] == 27 and resumed["best"] is not None
    after = _read(out)
    for name in before:
        np.testing.assert_array_equal(after[name], before[name], err_msg=name)
    rechunked = [a if a != "7" else "5" for a in GRID]  # other part boundaries would overlap these
    assert_one_line_error(*run_cli([*rechunked, "--out", str(out), "--resume"], capsys),
                          "holds another study (_study.json differs: chunk = 7 there, 5 here)")
    other = [a if a != "0:400:3" else "0:300:3" for a in GRID]
    assert_one_line_error(*run_cli([*other, "--out", str(out), "--resume"], capsys), "holds another study")
    (out / "mine.txt").write_text("not the study's")
    assert run_cli([*other, "--out", str(out), "--force", "--quiet"], capsys)[0] == 0
    assert (out / "mine.txt").read_text() == "not the study's"
    assert _read(out)["Ki_x"].max() == 300.0


@pytest.mark.parametrize("args, fragment", [
    (["grid", "--kp", "10:5:3", "--kd", "5:20:2", "--ki", "0:1:2"], "--kp 10:5:3 is decreasing"),
    (["grid", "--kp", "0:50:3", "--kd", "5:20:2", "--ki", "0:1:2", "--log"], "log spacing needs LO > 0"),
    (["grid", "--kp", "abc", "--kd", "5:20:2", "--ki", "0:1:2"], "--kp expects LO:HI:N"),
    (["grid", "--kp", "10:50:3", "--kd", "5:20:2", "--ki", "0:1:2", "--chunk", "0"], "chunk must be an integer >= 1"),
    (["montecarlo", "--samples", "10", "--spread", "1.5"], "spread must be in (0, 1)"),
    (["montecarlo", "--samples", "0", "--spread", "0.1"], "samples must be an integer >= 1"),
    (["montecarlo", "--samples", "10", "--spread", "0.1", "--resume", "--force"], "alternatives"),
])
def test_bad_study_options_are_one_line(args, fragment, tmp_path, capsys):
    from test_bad_input import assert_one_line_error, run_cli

    out = tmp_path / "study"
    assert_one_line_error(*run_cli([*args, "--horizon", "0.2", "--out", str(out)], capsys), fragment)
    assert not any(out.glob("part-*"))


@pytest.mark.slow
def test_a_local_dask_cluster_writes_the_same_rows_as_this_process(tmp_path, capsys):
    """Two single-threaded Dask worker processes (a LocalCluster on 127.0.0.1), each loading
    the kernel folder through the runtime alone: every column equal to the local run's."""
    from test_bad_input import run_cli

    for verb in (GRID, ["montecarlo", "--samples", "23", "--spread", "0.1", "--seed", "5", "--horizon", "0.5",
                        "--chunk", "6"]):
        local, dask = tmp_path / f"{verb[0]}-local", tmp_path / f"{verb[0]}-dask"
        assert run_cli([*verb, "--out", str(local), "--quiet"], capsys)[0] == 0
        code, _, err = run_cli([*verb, "--out", str(dask), "--quiet", "--workers", "2"], capsys)
        assert code == 0, err
        a, b = _read(local), _read(dask)
        assert list(a) == list(b)
        for name in a:
            np.testing.assert_array_equal(b[name], a[name], err_msg=f"{verb[0]} {name}")


@pytest.mark.parametrize("options, fragment", [
    (["--workers", "0"], "workers must be an integer between 1 and"),
    (["--workers", "two"], "--workers expects an integer"),
    (["--scheduler", "localhost:8786"], "a Dask scheduler address is tcp://HOST:PORT"),
    (["--scheduler", "tcp://localhost:99999"], "a Dask scheduler address is tcp://HOST:PORT"),
    (["--scheduler", "tcp://127.0.0.1:8786", "--workers", "2"], "alternatives"),
    (["--scheduler", "tcp://127.0.0.1:8786", "--timeout", "0"], "timeout must be > 0 s"),
    (["--scheduler", "tcp://127.0.0.1:9", "--timeout", "1"], "cannot reach the Dask scheduler at tcp://127.0.0.1:9 within 1 s"),
])
def test_bad_dask_options_are_one_line(options, fragment, tmp_path, capsys):
    """Port 9 (discard) on 127.0.0.1 has no scheduler: refused within the timeout, in one line."""
    import time

    from test_bad_input import assert_one_line_error, run_cli

    started = time.monotonic()
    assert_one_line_error(*run_cli([*GRID, "--out", str(tmp_path / "s"), *options], capsys), fragment)
    assert time.monotonic() - started < 30
    assert not any((tmp_path / "s").glob("part-*"))


def test_one_run_at_a_time_writes_a_study_and_resume_needs_the_same_kernel(sim, tmp_path):
    import fcntl
    import os

    from oscarm.errors import FileProblem
    from oscarm.tuning.study import grid

    out = tmp_path / "grid"
    grid([10.0, 20.0], [5.0], [0.0], simulator=sim, axes="x", out=out, chunk=1)
    fd = os.open(out / ".study.lock", os.O_RDWR)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as a run still writing would hold it
        with pytest.raises(FileProblem, match="being written by another run"):
            grid([10.0, 20.0], [5.0], [0.0], simulator=sim, axes="x", out=out, chunk=1, resume=True)
    finally:
        os.close(fd)
    record = json.loads((out / "_study.json").read_text())
    record["provenance"]["kernel"] = "0" * 16  # another build computed the parts there
    (out / "_study.json").write_text(json.dumps(record))
    (out / "part-000000000001.parquet").unlink()
    with pytest.raises(InvalidValue, match="was computed by kernel 0000000000000000.*would mix two builds"):
        grid([10.0, 20.0], [5.0], [0.0], simulator=sim, axes="x", out=out, chunk=1, resume=True)
    assert not (out / "part-000000000001.parquet").exists()


def test_bad_api_study_input_is_refused_before_the_folder_is_touched(sim, tmp_path):
    from oscarm.errors import InvalidType
    from oscarm.tuning.study import grid, montecarlo

    out = tmp_path / "study"
    with pytest.raises(InvalidValue, match="kp is a sequence of values"):
        grid(np.array(5.0), [1.0], [0.0], simulator=sim, out=out)
    with pytest.raises(InvalidType, match="simulator is a Simulator or a BoundLoop"):
        montecarlo(10, 0.1, 0, simulator=None, out=out)
    with pytest.raises(InvalidValue, match="gains has 3 values per gain, the model 2 task axes"):
        montecarlo(10, 0.1, 0, simulator=sim, gains=Gains.of(40.0, 10.0, 0.0, m=3), out=out)
    assert not out.exists()


def test_a_rotational_axis_column_is_in_rad():
    """The Parquet units follow each column's axis or joint: rad for rx and a revolute joint's
    angle, N m for its effort; m and N for a prismatic one's."""
    from types import SimpleNamespace

    from oscarm.tuning.study import column_units

    loop = SimpleNamespace(task_axes=("x", "rx"), joint_names=("slider", "j1"), joint_types=("PZ", "RX"),
                           base_joints=("slider",))
    units = column_units(loop)
    assert (units["rms_rx"], units["steady_state_error_rx"], units["rms_x"]) == ("rad", "rad", "m")
    assert (units["base_rms"], units["effort_rms_j1"], units["effort_rms_slider"]) == ("m", "N m", "N")
