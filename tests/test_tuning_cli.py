"""`oscarm sweep` and `oscarm gra`: the paper's tables from our simulations and from a CSV."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_bad_input import assert_one_line_error, run_cli
from test_grey import TABLE_1, TABLE_1_GAMMA

from oscarm.cli import main
from oscarm.simulation import Simulator
from oscarm.tuning.sweeps import PAPER_X_J, sweep

SWEEP_KEYS = {"families", "Gamma", "rank", "delta_min", "delta_max", "responses", "weights", "provenance"}
DESIGN_KEYS = {"gains", "x_j", "x_i", "delta", "gamma", "diverged", "grade", "responses", "discrete_stable"}


@pytest.mark.parametrize("axis", ["x", "y"])
def test_sweep_reproduces_the_papers_ranking_and_x_j(axis, capsys):
    """With the Table 1 step, 2 s at T = 1 ms, our x_j are within 2 % of the printed ones."""
    code, out, _ = run_cli(["sweep", "--axis", axis, "--json"], capsys)
    assert code == 0
    data = json.loads(out)
    assert set(data) == SWEEP_KEYS
    assert data["rank"] == {"Kd": 1, "Kp": 2, "Ki": 3}
    for family, designs in data["families"].items():
        assert all(set(d) == DESIGN_KEYS for d in designs)
        ours = np.array([d["x_j"] for d in designs])
        paper = np.array(PAPER_X_J[axis][family])
        np.testing.assert_allclose(ours, paper, rtol=0.02)
    assert data["provenance"]["axis"] == axis and "kernel_hash" in data["provenance"]


def test_sweep_gamma_close_to_table_1():
    table = sweep("x", simulator=Simulator())
    for family, gamma in TABLE_1_GAMMA.items():
        assert abs(table.Gamma[family] - gamma) < 5e-3


def test_sweep_flags_routh_violations_without_failing():
    families = {"Ki": ("Ki", (10.0, 500.0), {"Kp": 40.0, "Kd": 10.0}), "Kp": ("Kp", (10.0, 40.0), {"Kd": 10.0, "Ki": 0.0})}
    table = sweep("x", simulator=Simulator(), families=families)
    assert table.families["Ki"][1].diverged and not table.families["Ki"][0].diverged


def write_table_1(path):
    rows = ["family,gain,value,x_j"]
    for family, designs in TABLE_1.items():
        for value, design in zip((10, 20, 30, 40), designs):
            rows.append(f"{family},{family},{value},{design[0]}")
    path.write_text("\n".join(rows) + "\n")


def test_gra_grades_a_csv_like_the_papers_spreadsheet(tmp_path, capsys):
    csv_path = tmp_path / "table1.csv"
    write_table_1(csv_path)
    code, out, _ = run_cli(["gra", str(csv_path), "--json", "--out", str(tmp_path / "out")], capsys)
    assert code == 0
    data = json.loads(out)
    assert set(data) == SWEEP_KEYS
    for family, gamma in TABLE_1_GAMMA.items():
        assert round(data["Gamma"][family], 5) == gamma
    assert data["families"]["Kp"][0]["gains"] == {"Kp": 10.0}
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["grey.csv", "grey.json", "grey.md"]
    assert json.loads((tmp_path / "out" / "grey.json").read_text()) == data


@pytest.mark.parametrize("content, args, fragment", [
    ("family,gain,value\nKp,Kp,10\n", [], "missing column(s) x_j"),
    ("family,gain,value,x_j\nKp,Kp,10,0.01\n", [], "needs at least 2"),
    ("family,gain,value,x_j\nKp,Kp,10,0.01\nKp,Kp,20,0\n", [], "x_j must be > 0"),
    ("family,gain,value,x_j\nKp,Kp,10,0.01\nKp,Kp,20,-0.01\n", [], "x_j must be > 0"),
    ("family,gain,value,x_j\nKp,Kp,10,0.01\nKp,Kp,20,nan\n", [], "NaN"),
    ("family,gain,value,x_j\nKp,Kp,10,0.01\nKp,Kp,20,abc\n", [], "x_j: 'abc' is not a number"),
    ("family,gain,value,x_j\nKp,Kp,10,0.01\nKp,Kp,20,0.02\n", ["--zeta", "2"], "zeta must be in [0, 1]"),
    ("family,gain,value,x_j\nKp,Kp,10,0.01\nKp,Kp,20,0.02\n", ["--form", "other"], "unknown form"),
    ("family,gain,value,x_j\nKx,Kp,10,0.01\nKx,Kp,20,0.02\n", [], "unknown family 'Kx'"),
    ("family,gain,value,x_j\nKp,Kz,10,0.01\nKp,Kp,20,0.02\n", [], "unknown gain 'Kz'"),
    ("family,gain,value,x_j\nKp,Kp,inf,0.01\nKp,Kp,20,0.02\n", [], "value is infinite"),
    ("family,gain,value,x_j\nKp,Kp,10,0.01\nKp,Kp,10,0.02\n", [], "Kp = 10 repeats line 2"),
    ("family,gain,value,x_j\nKp,Kp,10,0.01\nKp,Kd,20,0.02\n", [], "a row of family Kp varies Kd"),
    ("family,gain,value,x_j\nKp,Kp,10,0.01\nKp,Kp,20\n", [], "expected the 4 columns"),
])
def test_gra_bad_input(tmp_path, capsys, content, args, fragment):
    csv_path = tmp_path / "m.csv"
    csv_path.write_text(content)
    out_dir = tmp_path / "out"
    assert_one_line_error(*run_cli(["gra", str(csv_path), *args, "--out", str(out_dir)], capsys), fragment)
    assert not out_dir.exists()


def test_gra_grades_several_responses_from_the_csv(tmp_path, capsys):
    """x_j stays the RMS column's name; the JSON carries the responses, the weights and each
    design's grade (the worked table of tests/test_grey.py)."""
    path = tmp_path / "m.csv"
    path.write_text("family,gain,value,x_j,settling_time\nKp,Kp,10,1,4\nKp,Kp,20,2,2\nKd,Kd,10,3,4\nKd,Kd,20,1,2\n")
    assert main(["gra", str(path), "--responses", "rms,settling_time", "--weights", "3,1", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["responses"] == ["rms", "settling_time"] and data["weights"] == [0.75, 0.25]
    assert data["provenance"]["form"] == "range"
    assert [d["grade"] for d in data["families"]["Kp"]] == pytest.approx([0.75 + 0.25 / 3, 0.625], rel=1e-15)
    assert main(["gra", str(path), "--responses", "rms,overshoot"]) == 2
    assert "missing column(s) overshoot" in capsys.readouterr().err
    # One response other than the RMS: the range form, graded on that column alone.
    assert main(["gra", str(path), "--responses", "settling_time", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["responses"] == ["settling_time"] and data["provenance"]["form"] == "range"
    assert [d["grade"] for d in data["families"]["Kp"]] == pytest.approx([1 / 3, 1.0], rel=1e-15)


def test_sweep_grades_the_responses_of_the_runs_it_made(capsys):
    """Each design's settling time (the horizon where it never settles), overshoot and mean
    actuator effort are those of the same design run alone."""
    from oscarm.experiment import Experiment, Gains
    from oscarm.simulation import Simulator

    responses = ["rms", "settling_time", "overshoot", "effort_rms"]
    assert main(["sweep", "--responses", ",".join(responses), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["responses"] == responses and data["weights"] == [0.25] * 4
    sim = Simulator(Experiment())
    for family, designs in data["families"].items():
        for d in designs[::3]:
            g = d["gains"]
            run = sim.run(Gains.of([g["Kp"], 40.0], [g["Kd"], 10.0], [g["Ki"], 0.0]))
            m = run.metrics
            settling = m["settling_time"][0, 0]
            expected = {"rms": m["rms"][0, 0], "settling_time": sim.experiment.horizon if np.isnan(settling) else settling,
                        "overshoot": np.nan_to_num(m["overshoot"][0, 0]), "effort_rms": m["effort_rms"][0].mean()}
            for r in responses:
                assert d["responses"][r]["value"] == pytest.approx(expected[r], rel=1e-12), (family, r)
            assert d["grade"] == pytest.approx(sum(0.25 * d["responses"][r]["gamma"] for r in responses), rel=1e-12)


def test_tune_on_one_weighted_response_minimises_it(capsys):
    """Weights (0, 1) on (rms, overshoot): the range-form grade then falls with the overshoot
    alone, so every search keeps a candidate of least overshoot among those it ran."""
    assert main(["tune", "--axis", "x", "--responses", "rms,overshoot", "--weights", "0,1", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert "overshoot" in data["search"]["objective"]
    tuned = [s for s in data["steps"] if s["tuned"]]
    assert tuned and all(s["overshoot"] is not None for s in tuned)
    overshoots = [s["overshoot"] for s in data["steps"] if s["axis"] == "x"]
    assert all(b <= a + 1e-12 for a, b in zip(overshoots, overshoots[1:]))  # never worse than the current value


def test_the_papers_printed_sequence_stands_beside_the_papers_run_only(capsys):
    """tune's text shows the paper's (Kp, Kd, Ki) beside the built-in model with its own values
    and the default experiment, not beside a changed parameter (the sweep's rule too)."""
    code, out, err = run_cli(["tune", "--axis", "x"], capsys)
    assert code == 0 and "paper (Kp, Kd, Ki)" in out and "(50, 15, 70)" in out, err
    code, out, err = run_cli(["tune", "--axis", "x", "--set", "m2=3.0"], capsys)
    assert code == 0 and "paper (Kp, Kd, Ki)" not in out and "(50, 15, 70)" not in out, err


def test_sweep_takes_simulates_experiment_flags(capsys):
    """sweep --horizon 1 --null-space-gain 0 --mode continuous grades what the same experiment,
    given as an Experiment, grades."""
    from oscarm.experiment import Experiment

    assert main(["sweep", "--horizon", "1", "--mode", "continuous", "--json"]) == 0
    flags = json.loads(capsys.readouterr().out)
    api = sweep("x", simulator=Simulator(Experiment(horizon=1.0, mode="continuous")))
    assert flags["Gamma"] == pytest.approx(api.Gamma, rel=1e-12)
    assert flags["provenance"]["experiment"]["horizon"] == 1.0 and flags["provenance"]["experiment"]["mode"] == "continuous"


@pytest.mark.parametrize("argv, fragment", [
    (["sweep", "--controller", "zn"], "sweep varies the CCTC gains Kp, Kd, Ki; controller = 'zn' takes its gains"),
    (["tune", "--controller", "zn"], "tune varies the CCTC gains Kp, Kd, Ki; controller = 'zn'"),
    (["grid", "--controller", "zn", "--kp", "1:2:2", "--kd", "1:2:2", "--ki", "0:1:2", "--out", "g"],
     "grid varies the CCTC gains"),
    (["simulate", "--controller", "zn", "--kp", "100,100"], "--kp, --kd and --ki set the CCTC gains; the Ziegler-Nichols"),
])
def test_gain_studies_of_the_zn_controller_are_refused(argv, fragment, tmp_path, monkeypatch, capsys):
    """The ZN controller's gains come from zn_ku, zn_tu, zn_N: a gain study of it would run every
    design alike (it printed a table of equal RMS errors and 'tuned' them)."""
    monkeypatch.chdir(tmp_path)
    assert_one_line_error(*run_cli(argv, capsys), fragment)
    assert not (tmp_path / "g").exists()


def test_simulate_prints_the_zn_settings_for_the_zn_controller(capsys):
    code, out, _ = run_cli(["simulate", "--controller", "zn", "--horizon", "0.2"], capsys)
    assert code == 0 and "zn_ku = 3.43, zn_tu = 2.88 s, zn_N = 10" in out and "Kp =" not in out


def test_a_search_that_ends_at_its_range_says_so(capsys):
    """Kd searched over [1, 5] ends at 5 (the most damping there gives the least RMS): a larger
    value may do better, and tune says so; Ki ending at the bottom (near 0) is not said."""
    code, out, err = run_cli(["tune", "--axis", "x", "--gain-range", "1:5", "--points", "5", "--json"], capsys)
    assert code == 0, err
    data = json.loads(out)
    assert data["final"]["x"]["Kd"] == 5.0 and data["search"]["range"] == [1.0, 5.0] and data["search"]["points"] == 5
    assert data["final"]["x"]["Ki"] == 1.0
    warning, = [line for line in err.splitlines() if "search stopped" in line]
    assert warning.startswith("oscarm: warning: the search stopped at the top of its range [1, 5] for Kd = 5 on x")
    assert "Ki" not in warning
    assert_one_line_error(*run_cli(["tune", "--gain-range", "20"], capsys), "--gain-range expects LO:HI")
    assert_one_line_error(*run_cli(["tune", "--gain-range", "1:inf"], capsys), "must be finite with 0 < LO < HI")
    assert_one_line_error(*run_cli(["tune", "--points", "1"], capsys), "at least 2 points (got [0.1, 200], 1 points)")


def test_the_zn_comparison_takes_its_horizon(capsys):
    code, out, err = run_cli(["tune", "--axis", "x", "--zn", "--zn-horizon", "3", "--json"], capsys)
    assert code == 0, err
    assert json.loads(out)["ziegler_nichols_comparison"]["horizon"] == 3.0
    assert_one_line_error(*run_cli(["tune", "--zn", "--zn-horizon", "0"], capsys), "--zn-horizon must be > 0 s")


def test_the_reproduction_runs_fig7s_range_without_the_range_warning():
    """Fig. 7's range leaves Kp at its top on the paper's arm: tune says so, the reproduction
    (report, rig), which shows the gains and has no --gain-range, does not."""
    import warnings

    from oscarm.errors import OscarmWarning
    from oscarm.experiment import Experiment
    from oscarm.tuning.modification import FIG7, modification_process

    sim = Simulator(Experiment())
    order = {"x": ["Kp"]}
    with pytest.warns(OscarmWarning, match="the search stopped at the top of its range"):
        told = modification_process(FIG7.start, ("x",), order=order, simulator=sim, points=5)
    with warnings.catch_warnings():
        warnings.simplefilter("error", OscarmWarning)
        quiet = modification_process(FIG7.start, ("x",), order=order, simulator=sim, points=5, warn_at_range_top=False)
    assert told.final == quiet.final and quiet.final["x"]["Kp"] == FIG7.gain_range[1]
