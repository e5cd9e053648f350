"""The emulated rig of the paper's experiments (oscarm.rig, Figs. 10, 11, 13): one assumptions
file, every value with its reason; the printed X sequence run as printed; results equal to
direct simulations of the file's experiment, seeded and bit for bit the same on a rerun."""

from __future__ import annotations

import tomllib
from dataclasses import replace

import numpy as np
import pytest

from oscarm.errors import InvalidValue
from oscarm.experiment import Gains
from oscarm.rig import RIG_FILE, load_rig, run_rig
from oscarm.simulation import Simulator

#: Section 5.3's experimental sequence for X, as printed in the paper.
PRINTED_X = [(50.0, 40.0, 30.0), (50.0, 1.0, 30.0), (100.0, 1.0, 30.0), (100.0, 1.0, 4.0)]


@pytest.fixture(scope="module")
def study():
    return run_rig(quick=True)


def test_every_value_of_the_rig_is_in_its_file_with_a_reason():
    rig = load_rig()
    data = tomllib.loads(RIG_FILE.read_text())
    assert set(data["assumptions"]) == set(data["experiment"]) | set(data["rig"])
    for name, value in data["experiment"].items():
        got = getattr(rig.experiment, name)
        assert (tuple(value) if isinstance(value, list) else value) == got, name
    # What makes it a rig, not the ideal loop: sampled, quantised, noisy, late, limited.
    e = rig.experiment
    assert e.mode == "sampled" and e.quantization > 0 and e.noise_std > 0 and e.delay
    assert np.isfinite(np.asarray(e.torque_limit, float)).all()
    assert rig.sequence_x == tuple(PRINTED_X) and rig.start == PRINTED_X[0]
    assert all(len(reason) > 10 for reason in rig.assumptions.values())


@pytest.mark.parametrize("edit, fragment", [
    (lambda t: t.replace('delay = "the controller acts', 'delayed = "the controller acts'), "delay has no reason"),
    (lambda t: t + 'extra = "a reason for nothing"\n', "gives a reason for extra"),
    (lambda t: t + "[rigg]\n", "rigg"),
    (lambda t: t.replace("start = [50.0, 40.0, 30.0]", "start = [50.0, 40.0]"), r"start must be \[Kp, Kd, Ki\]"),
])
def test_a_bad_rig_file_is_refused_in_one_line(edit, fragment, tmp_path):
    path = tmp_path / "rig.toml"
    path.write_text(edit(RIG_FILE.read_text()))
    with pytest.raises(InvalidValue, match=fragment) as info:
        load_rig(path)
    assert "\n" not in str(info.value)


def test_fig10a_runs_the_printed_sequence_on_the_rig(study):
    rig = load_rig()
    sim = Simulator(rig.experiment)
    runs = study["runs"]["fig10a"]
    assert len(runs) == len(PRINTED_X)
    for (label, result), g in zip(runs.items(), PRINTED_X):
        assert label == f"(Kp, Kd, Ki) = ({g[0]:g}, {g[1]:g}, {g[2]:g})"
        np.testing.assert_array_equal(result.gains[0], [g[0], PRINTED_X[0][0], g[1], PRINTED_X[0][1], g[2], PRINTED_X[0][2]])
        direct = sim.run(Gains.of([g[0], 50.0], [g[1], 40.0], [g[2], 30.0]))
        np.testing.assert_array_equal(result.e, direct.e)
    # The realism acts: without noise, quantisation and delay the same gains track otherwise.
    ideal = Simulator(replace(rig.experiment, noise_std=0.0, quantization=0.0, delay=False)).run(
        Gains.of([100.0, 50.0], [1.0, 40.0], [4.0, 30.0]))
    assert np.abs(ideal.e - runs[next(reversed(runs))].e).max() > 1e-6


def test_the_grey_gains_hold_x_as_printed_and_tune_y_on_the_rig(study):
    final = study["final"]
    assert final["x"] == {"Kp": 100.0, "Kd": 1.0, "Ki": 4.0}
    steps = study["modification"]["steps"]
    assert {s["axis"] for s in steps} == {"y"} and steps[0]["gains"] == {"Kp": 50.0, "Kd": 40.0, "Ki": 30.0}
    assert steps[-1]["gains"] == final["y"]
    # Each step of the 1-D searches keeps the smallest RMS: the Y error does not grow.
    rms = [s["rms"] for s in steps]
    assert all(b <= a for a, b in zip(rms, rms[1:]))
    grey = study["summary"]["fig11"]["grey PID"]
    start = next(iter(study["summary"]["fig10b"].values()))
    assert not grey["diverged"] and grey["y"]["rms"] <= start["y"]["rms"]
    # Fig. 11's Ziegler-Nichols run is Eq. 31 on the rig: the ZN controller with the rig's realism.
    zn = Simulator(replace(load_rig().experiment, controller="zn")).run(allow_unstable=True)
    np.testing.assert_array_equal(study["runs"]["fig11"]["Ziegler-Nichols"].e, zn.e)
    assert study["runs"]["fig11"]["Ziegler-Nichols"].experiment.noise_std > 0


def test_the_rig_is_seeded_bit_for_bit(study):
    again = run_rig(quick=True)
    for fig, runs in study["runs"].items():
        for label, result in runs.items():
            np.testing.assert_array_equal(result.e, again["runs"][fig][label].e, err_msg=f"{fig} {label}")
