"""The Fig. 7 modification process and the Ziegler-Nichols baseline (Eq. 31)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from test_bad_input import assert_one_line_error, run_cli

from oscarm.experiment import Experiment, Gains, ziegler_nichols
from oscarm.simulation import Simulator, simulate
from oscarm.tuning.modification import modification_process, zn_comparison


@pytest.fixture(scope="module")
def sim():
    return Simulator(Experiment())


@pytest.fixture(scope="module")
def process(sim):
    return modification_process((50.0, 60.0, 70.0), ("x",), simulator=sim, points=21)


def test_order_follows_the_grey_ranking(process):
    assert process.order == {"x": ("Kd", "Kp", "Ki")}
    assert [s.tuned for s in process.steps] == [None, "Kd", "Kp", "Ki"]


def test_an_axis_not_tuned_keeps_its_start_gains(process):
    assert process.tuned_axes == ("x",)
    assert process.final["y"] == {"Kp": 50.0, "Kd": 60.0, "Ki": 70.0}
    with pytest.raises(TypeError):
        process.final["x"]["Kp"] = 1.0  # results are immutable


def test_each_step_never_worsens_the_objective(process):
    rms = [s.rms for s in process.steps]
    assert all(b <= a for a, b in zip(rms, rms[1:]))
    assert rms[-1] < 0.5 * rms[0]


def test_each_step_is_the_minimum_of_its_search(process, sim):
    """Re-simulate the chosen value's grid neighbours independently: none is better."""
    values = np.geomspace(0.1, 200.0, 21)
    for before, after in zip(process.steps, process.steps[1:]):
        gain = after.tuned
        chosen = after.gains[gain]
        neighbours = [v for v in values if v != chosen and abs(np.log(v / chosen)) < 0.45]
        for v in neighbours:
            g = dict(after.gains, **{gain: v})
            if g["Ki"] >= g["Kd"] * g["Kp"]:
                continue
            r = sim.run(Gains.of([g["Kp"], 40.0], [g["Kd"], 10.0], [g["Ki"], 0.0]), store_trajectories=False)
            assert r.metrics["rms"][0, 0] >= after.rms - 1e-15


def test_settling_improves_like_the_papers(process):
    """Section 5.2: tuning Kd first leaves a long settling time (paper 2.2 s), Kp then Ki cut it
    (paper 0.8 s). Ours: about 1.8 s after Kd, below 1 s at the end."""
    after_kd, final = process.steps[1], process.steps[-1]
    assert after_kd.settling_time is not None and final.settling_time is not None
    assert final.settling_time < after_kd.settling_time
    assert final.settling_time < 1.2


def test_ziegler_nichols_settings_and_comparison(process):
    from dataclasses import replace

    zn = ziegler_nichols(3.43, 2.88)
    assert zn["kc"] == pytest.approx(2.058) and zn["Ti"] == pytest.approx(1.44) and zn["Td"] == pytest.approx(0.36)
    assert (zn["Kp"] == pytest.approx(2.058) and zn["Ki"] == pytest.approx(2.058 / 1.44)
            and zn["Kd"] == pytest.approx(2.058 * 0.36))
    assert zn["Ki"] < zn["Kd"] * zn["Kp"]  # inside Eq. 22, barely
    ten = Experiment(horizon=10.0)
    comparison = zn_comparison({"x": process.final["x"], "y": {"Kp": 40.0, "Kd": 10.0, "Ki": 0.0}},
                               simulator=Simulator(ten), zn_simulator=Simulator(replace(ten, controller="zn")))
    z, g = comparison.zn_metrics["x"], comparison.grey_metrics["x"]
    assert g["rms"] < z["rms"]
    assert g["steady_state_error"] < z["steady_state_error"]
    # The ZN run is the plain ZN experiment; the grey run the gains given.
    direct = simulate(replace(ten, controller="zn")).summary()
    assert comparison.zn_metrics["x"]["rms"] == direct["x"]["rms"]
    assert comparison.as_dict()["ziegler_nichols"]["settings"]["kc"] == pytest.approx(2.058)


def test_zn_loop_is_lightly_damped():
    """The paper's k_u, t_u give Kp = 2.06, Ki = 1.43, Kd = 0.74 on a double integrator: a slow,
    lightly damped step response that overshoots by more than half the step and has not settled
    within 5 s."""
    r = simulate(Experiment(controller="zn", horizon=5.0))
    assert r.summary()["x"]["settling_time"] is None
    assert r.summary()["x"]["overshoot"] > 0.5


def test_tune_cli_json(capsys):
    code, out, _ = run_cli(["tune", "--axis", "x", "--json"], capsys)
    assert code == 0
    data = json.loads(out)
    assert set(data) == {"steps", "order", "final", "search", "variant", "provenance"}
    # What it ran, whole: the experiment as an experiment file takes it, and the kernel.
    from oscarm.experiment import Experiment, experiment_from_mapping
    from oscarm.simulation import Simulator

    assert experiment_from_mapping(data["provenance"]["experiment"]) == Simulator(Experiment()).experiment
    assert data["provenance"]["kernel_hash"] and data["provenance"]["parameters"]["m2"] > 0
    assert data["final"]["x"]["Ki"] == pytest.approx(0.1)


def test_tune_one_axis_with_zn_compares_every_axis(capsys):
    """Was a crash ("closed loop input gains must have 6 columns, got (1, 3)"): the axis not
    tuned runs at its start gains beside the tuned one."""
    code, out, err = run_cli(["tune", "--axis", "x", "--zn", "--json"], capsys)
    assert code == 0, err
    data = json.loads(out)["ziegler_nichols_comparison"]
    assert set(data["grey"]["gains"]) == {"x", "y"}
    assert data["grey"]["gains"]["y"] == {"Kp": 50.0, "Kd": 60.0, "Ki": 70.0}
    assert data["horizon"] == 20.0


def test_tune_zn_reports_a_diverged_ziegler_nichols_run(tmp_path, capsys):
    """Was a crash in the text output (None formatted as a number): a ZN loop too weak to hold
    the spring base (k_u = 0.3) diverges, and the table says when and why, and that Jury's test
    of the nominal loop refuses it."""
    config = tmp_path / "zn.toml"
    config.write_text("[experiment]\nzn_ku = 0.3\n")
    code, out, err = run_cli(["tune", "--axis", "x", "--zn", "--config", str(config), "--json"], capsys)
    assert code == 0, err
    comparison = json.loads(out)["ziegler_nichols_comparison"]["ziegler_nichols"]
    zn = comparison["metrics"]
    assert zn["diverged"] and zn["diverged_reason"] == "base_bound:x_b" and zn["x"]["rms"] is None
    # The nominal loop's test foresaw it (the setting is run as given, and judged).
    assert comparison["stability"]["stable"] is False and comparison["stability"]["radius"] > 1
    code, out, err = run_cli(["tune", "--axis", "x", "--zn", "--config", str(config)], capsys)
    assert code == 0, err
    assert "  the Ziegler-Nichols loop is unstable (Jury: spectral radius" in out
    assert f"  ziegler_nichols diverged at t = {zn['diverged_at']:.3f} s (base_bound:x_b)" in out.splitlines()
    assert "  grey            x: RMS " in out


def test_tune_zn_uses_the_model_given(capsys):
    """Was: --zn ignored --params and ran the 2R. On the 3R fixture the grey-tuned run is the
    3R's (its tip starts elsewhere, so its base and efforts differ from the 2R's)."""
    args = ["tune", "--axis", "x", "--zn", "--json"]
    code, out2r, _ = run_cli(args, capsys)
    code3, out3r, err = run_cli([*args, "--params", str(Path(__file__).parent / "fixtures" / "planar3r.toml")], capsys)
    assert code == code3 == 0, err
    def effort(out, run):
        return json.loads(out)["ziegler_nichols_comparison"][run]["metrics"]["effort_rms"]
    for run in ("grey", "ziegler_nichols"):  # both runs use the model given
        assert set(effort(out2r, run)) == {"x_b", "theta1", "theta2"}
        assert set(effort(out3r, run)) == {"slider", "theta1", "theta2", "theta3"}


@pytest.mark.parametrize("args, fragment", [
    (["--start", "50,60"], "--start needs 3 values"),
    (["--start", "50,60,5000"], "Routh condition"),
    (["--axis", "z"], "unknown axis 'z'"),
])
def test_tune_bad_input(args, fragment, capsys):
    assert_one_line_error(*run_cli(["tune", *args], capsys), fragment)
