"""`oscarm simulate`: JSON against the Python API, output files, and every bad input."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from test_bad_input import assert_one_line_error, run_cli

from oscarm.errors import FileProblem, MissingFile
from oscarm.experiment import TABLE_STEP, Experiment, Gains
from oscarm.runtime import SimulationResult
from oscarm.simulation import simulate

KEYS = {"x", "y", "base_rms", "base_peak", "diverged", "diverged_at", "diverged_reason", "variant", "q0", "q0_source",
        "passive_base_joints", "effort_rms"}
AXIS_KEYS = {"rms", "settling_time", "overshoot", "steady_state_error"}


def test_simulate_json_equals_the_api(capsys):
    code, out, _ = run_cli(["simulate", "--json", "--kp", "30,20", "--kd", "8,9", "--ki", "1,2"], capsys)
    assert code == 0
    data = json.loads(out)
    assert set(data) == KEYS and set(data["x"]) == AXIS_KEYS
    api = simulate(Experiment(), Gains.of([30, 20], [8, 9], [1, 2])).summary()
    for axis in ("x", "y"):
        assert data[axis] == api[axis]
    assert data["base_rms"] == api["base_rms"] and data["diverged"] is False and data["diverged_at"] is None
    assert data["effort_rms"] == api["effort_rms"] and set(data["effort_rms"]) == {"x_b", "theta1", "theta2"}


def test_simulate_realism_flags_equal_the_api(capsys):
    code, out, _ = run_cli(["simulate", "--json", "--noise-std", "1e-4", "--noise-seed", "3", "--quantization", "1e-4",
                            "--delay", "--torque-limit", "8", "--horizon", "0.5"], capsys)
    assert code == 0
    api = simulate(Experiment(noise_std=1e-4, noise_seed=3, quantization=1e-4, delay=True, torque_limit=8.0,
                              horizon=0.5)).summary()
    exact = simulate(Experiment(horizon=0.5)).summary()
    data = json.loads(out)
    assert data["x"] == api["x"] and data["y"] == api["y"] and data["base_rms"] == api["base_rms"]
    assert data["x"] != exact["x"]


def test_simulate_defaults_are_documented_ones(capsys):
    code, out, _ = run_cli(["simulate", "--json"], capsys)
    default = json.loads(out)
    code, out, _ = run_cli(["simulate", "--json", "--kp", "40", "--kd", "10", "--ki", "0",
                            "--step", ",".join(map(str, TABLE_STEP)), "--horizon", "2"], capsys)
    assert json.loads(out) == default


def test_simulate_config_file_and_flags_override(tmp_path, capsys):
    config = tmp_path / "exp.toml"
    config.write_text("[experiment]\nhorizon = 1.0\nreference = 'quintic'\nmove_time = 0.5\n"
                      "[gains]\nKp = [25.0, 35.0]\nKd = 9.0\n")
    code, out, _ = run_cli(["simulate", "--config", str(config), "--json"], capsys)
    from_file = json.loads(out)
    api = simulate(Experiment(horizon=1.0, reference="quintic", move_time=0.5), Gains.of([25, 35], 9, 0)).summary()
    assert from_file["x"] == api["x"]
    code, out, _ = run_cli(["simulate", "--config", str(config), "--kp", "50", "--json"], capsys)
    overridden = json.loads(out)
    api = simulate(Experiment(horizon=1.0, reference="quintic", move_time=0.5), Gains.of(50, 9, 0)).summary()
    assert overridden["y"] == api["y"]


def test_simulate_writes_csv_png_and_json(tmp_path, capsys):
    out_dir = tmp_path / "run"
    code, out, _ = run_cli(["simulate", "--out", str(out_dir), "--horizon", "0.5", "--disturbance", "sine"], capsys)
    assert code == 0
    assert sorted(p.name for p in out_dir.iterdir()) == ["metrics.json", "response.png", "result.npz", "trajectory.csv"]
    with open(out_dir / "trajectory.csv") as fh:
        rows = list(csv.reader(fh))
    header = rows[0]
    assert header[:3] == ["t [s]", "H_x [m]", "H_y [m]"]
    assert "q_x_b [m]" in header and "q_theta1 [rad]" in header and "tau_theta1 [N m]" in header and "tau_x_b [N]" in header
    assert len(rows) == 1 + 501
    data = np.array(rows[1:], dtype=float)
    api = simulate(Experiment(horizon=0.5, disturbance="sine"))
    np.testing.assert_array_equal(data[:, header.index("e_y [m]")], api.e[0, :, 1])
    assert (out_dir / "response.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    record = json.loads((out_dir / "metrics.json").read_text())
    assert record["metrics"]["x"] == api.summary()["x"]
    # The whole result beside them: the API's run, and the CSV's columns bit for bit.
    saved = SimulationResult.load(out_dir / "result.npz")
    assert saved == api
    assert SimulationResult.load(out_dir) == api  # the folder --out wrote
    for name in ("metrics.json", "elsewhere.json"):  # one there, one not: the same line
        with pytest.raises(FileProblem, match="a JSON file, not a saved result: load the result.npz beside it"):
            SimulationResult.load(out_dir / name)
    np.testing.assert_array_equal(data[:, header.index("q_theta1 [rad]")], saved.q[0, :, saved.joint_names.index("theta1")])


@pytest.mark.parametrize(
    "args, fragments",
    [
        (["--kp", "0,40"], ("Kp must be > 0",)),
        (["--kd", "-1"], ("Kd must be > 0",)),
        (["--ki", "-1"], ("Ki must be >= 0",)),
        (["--ki", "500"], ("design 0 axis x: Ki = 500", "violates the Routh condition (Eq. 22)", "--allow-unstable")),
        (["--dt", "0.002"], ("dt (0.002 s) must not exceed the sampling period T (0.001 s)",)),
        (["--reference", "square"], ("unknown reference 'square'",)),
        (["--disturbance", "quake"], ("unknown disturbance 'quake'",)),
        (["--mode", "fast"], ("unknown mode 'fast'",)),
        (["--horizon", "0"], ("horizon must be > 0",)),
        (["--horizon", "-1"], ("horizon must be > 0",)),
        (["--horizon", "abc"], ("--horizon expects a number",)),
        (["--noise-seed", "1.5"], ("--noise-seed expects an integer",)),
        (["--torque-limit", "0"], ("torque_limit must be > 0",)),
        (["--delay", "--mode", "continuous"], ("need mode = 'sampled'",)),
        (["--kp", "40,40,40"], ("--kp needs 2 values",)),
        (["--model-error", "m9=1.1"], ("model error names 'm9'",)),
        (["--model-error", "m2=-1"], ("must be a positive number",)),
        (["--model-error", "uniform:x"], ("uniform:WIDTH",)),
        (["--frobnicate"], ("unrecognized arguments: --frobnicate",)),
    ],
)
def test_simulate_bad_input(args, fragments, capsys, tmp_path):
    out_dir = tmp_path / "out"
    assert_one_line_error(*run_cli(["simulate", *args, "--out", str(out_dir)], capsys), *fragments)
    assert not out_dir.exists()
    assert [p for p in tmp_path.iterdir()] == []


def test_unstable_runs_with_allow_unstable(capsys):
    code, out, _ = run_cli(["simulate", "--ki", "500", "--allow-unstable", "--json", "--horizon", "0.5"], capsys)
    assert code == 0 and set(json.loads(out)) == KEYS


@pytest.mark.parametrize("text, fragment", [
    ("[experiment]\nhorizon = nan\n", "horizon is NaN"),
    ("[experiment]\nstep = [0.01, nan]\n", "step is NaN"),
    ("[gains]\nKp = [nan, 40.0]\n", "gains.Kp is NaN"),
    ("[experiment]\nhorizn = 2.0\n", "unknown experiment field 'horizn'"),
    ("[experiment]\nstep = 0.01\n", "step needs 2 values"),
    ("[experiment]\ninitial_joints = {theta1 = 'x'}\n", "initial_joints['theta1']: 'x' is not a number"),
    ("[experiment]\nnoise_seed = 1.5\n", "noise_seed must be an integer (got 1.5)"),
    ("[experiment]\nhorizon = 'long'\n", "horizon: 'long' is not a number"),
    ("[experiment]\nhorizon = inf\n", "horizon is infinite"),
    ("[experiment]\ndelay = 1\n", "delay must be true or false"),
    ("[gains]\nKp = 'abc'\n", "gains.Kp: 'abc' is not a number"),
    ("[gains]\nKp = [1.0, 2.0, 3.0]\n", "gains.Kp needs 1 or 2 values"),
    ("[gains]\nKq = 1.0\n", "unknown gain in [gains] 'Kq'"),
    ("[experiment\n", "invalid TOML"),
])
def test_bad_experiment_file(tmp_path, capsys, text, fragment):
    config = tmp_path / "bad.toml"
    config.write_text(text)
    out_dir = tmp_path / "out"
    assert_one_line_error(*run_cli(["simulate", "--config", str(config), "--out", str(out_dir)], capsys), fragment)
    assert not out_dir.exists()


def test_simulate_animate_writes_a_gif(tmp_path, capsys):
    from PIL import Image

    out_dir = tmp_path / "anim"
    code, _, _ = run_cli(["simulate", "--horizon", "0.4", "--out", str(out_dir), "--animate", "--quiet"], capsys)
    assert code == 0
    gif = Image.open(out_dir / "animation.gif")
    assert gif.format == "GIF" and gif.n_frames == 11  # 25 frames/s over 0.4 s, both ends


def test_animate_needs_out(capsys):
    assert_one_line_error(*run_cli(["simulate", "--animate"], capsys), "--animate needs --out")


def test_animate_draws_any_arm_from_its_own_kinematics(tmp_path, capsys):
    """The 3R fixture: a GIF of one frame per 1/25 s, drawn from ModelDescription.chain_points,
    whose tip (numeric Pinocchio on the URDF) is the compiled kernel's tip H at every frame."""
    from PIL import Image

    from oscarm.runtime.output import animation_frames
    from oscarm.urdf import load_description

    out = tmp_path / "run"
    params = str(Path(__file__).parent / "fixtures" / "planar3r.toml")
    code, _, err = run_cli(["simulate", "--params", params, "--horizon", "0.4", "--out", str(out), "--animate", "--quiet"],
                           capsys)
    assert code == 0, err
    with Image.open(out / "animation.gif") as gif:
        assert gif.n_frames == 11  # 0, 0.04, ..., 0.4 s
    result = simulate(Experiment(horizon=0.4), params=params)
    frames = animation_frames(result)
    points, edges = load_description(params).chain_points(result.q[0, frames])
    np.testing.assert_allclose(points[:, -1, :2], result.H[0, frames], rtol=0, atol=1e-12)
    assert edges[-1][1] == points.shape[1] - 1 and len(edges) == points.shape[1] - 1


def test_bench_outside_a_checkout(capsys, monkeypatch, tmp_path):
    from oscarm.symbolic import _bridge

    monkeypatch.setattr(_bridge, "SOURCE_DIR", str(tmp_path))
    assert_one_line_error(*run_cli(["bench"], capsys), "no benchmarks at")


def test_a_results_provenance_names_the_versions_and_the_build(tmp_path, capsys):
    """metrics.json (and SimulationResult.provenance) carries what made the numbers: oscarm,
    numpy and Python running them, the CasADi and Pinocchio that derived the kernel, and the
    compiler and flags that built it, beside the kernel's hash."""
    import platform
    from importlib.metadata import version

    import casadi
    import pinocchio

    out = tmp_path / "run"
    code, _, err = run_cli(["simulate", "--horizon", "0.2", "--out", str(out), "--quiet"], capsys)
    assert code == 0, err
    provenance = json.loads((out / "metrics.json").read_text())["provenance"]
    assert provenance["versions"] == {"oscarm": version("oscarm"), "numpy": np.__version__,
                                      "python": platform.python_version(), "casadi": casadi.__version__,
                                      "pinocchio": pinocchio.__version__}
    manifest = json.loads((Path(provenance["kernel"]) / "manifest.json").read_text())
    assert provenance["build"] == {k: manifest["build"][k] for k in ("compiler_version", "flags", "target_isa")}
    assert provenance["kernel_hash"] == manifest["hash"]


def test_a_result_pickles_read_only_and_compares_by_value():
    """A rerun equals the first run (NaN for NaN where a design diverged); a pickled result comes
    back equal and still read-only; another design's result is unequal."""
    import pickle

    from oscarm.simulation import Simulator

    sim = Simulator(Experiment())
    designs = Gains.of([[40.0, 40.0], [4000.0, 40.0]], [[10.0, 10.0], [1.0, 10.0]], 0.0)
    first = sim.run(designs, allow_unstable=True)
    assert first.metrics["diverged"].tolist() == [False, True]  # NaN rows in the comparison
    assert first == sim.run(designs, allow_unstable=True)
    back = pickle.loads(pickle.dumps(first))
    assert back == first and not back.e.flags.writeable and not back.metrics["rms"].flags.writeable
    with pytest.raises(ValueError, match="read-only"):
        back.q[0, 0, 0] = 1.0
    assert sim.run(Gains.of(41.0, 10.0, 0.0, m=2)) != first
    # The same numbers by another path are the same data (the provenance says which path).
    scalar = sim.run(designs, allow_unstable=True, path="scalar")
    assert scalar == first and scalar.provenance["path"] != first.provenance["path"]


def test_a_saved_result_loads_back_equal_bit_for_bit(tmp_path):
    """save/load: every array bit for bit (a diverged design's NaNs and its reason included), the
    experiment, names and provenance as they were, read-only; a metrics-only result too; numpy
    alone reads the arrays."""
    from oscarm.simulation import Simulator

    sim = Simulator(Experiment(horizon=1.0, disturbance="sine", model_error={"m2": 1.1}))
    designs = Gains.of([[40.0, 40.0], [4000.0, 40.0]], [[10.0, 10.0], [1.0, 10.0]], 0.0)
    result = sim.run(designs, allow_unstable=True)
    assert result.metrics["diverged"].tolist() == [False, True]
    path = result.save(tmp_path / "sub" / "run")
    assert path == tmp_path / "sub" / "run.npz" and [p.name for p in path.parent.iterdir()] == ["run.npz"]
    assert SimulationResult.load(tmp_path / "sub" / "run") == result  # the name save was given
    back = SimulationResult.load(path)
    assert back == result and back.experiment == result.experiment and back.provenance == result.provenance
    for name in ("q", "v", "tau", "e", "H", "Hd", "base", "gains", "t", "x_eq", "H0"):
        assert getattr(back, name).tobytes() == getattr(result, name).tobytes(), name
    assert back.metrics["diverged_reason"].tolist() == result.metrics["diverged_reason"].tolist()
    assert not back.q.flags.writeable and not back.metrics["rms"].flags.writeable
    with np.load(path, allow_pickle=False) as raw:
        np.testing.assert_array_equal(raw["metrics/rms"], result.metrics["rms"])
    lean = sim.run(designs, allow_unstable=True, store_trajectories=False)
    again = SimulationResult.load(lean.save(tmp_path / "lean.npz"))
    assert again == lean and again.q is None


def test_a_result_file_that_is_not_one_is_refused_in_one_line(tmp_path, monkeypatch):
    """A missing, foreign, damaged or cut-short file is one line naming it; a save that fails
    half way leaves neither the file nor a partial one, and an older file stays as it was."""
    result = simulate(Experiment(horizon=0.05))
    with pytest.raises(MissingFile, match="loading a simulation result: .*nowhere.npz"):
        SimulationResult.load(tmp_path / "nowhere.npz")
    (tmp_path / "text.npz").write_text("t,x\n0,1\n")
    np.savez(tmp_path / "foreign.npz", a=np.zeros(3))
    np.save(tmp_path / "one.npy", np.zeros(3))
    good = result.save(tmp_path / "good.npz")
    assert good.stat().st_mode & 0o777 == 0o666 & ~_umask()  # as any file written here, not the owner's alone
    (tmp_path / "cut.npz").write_bytes(good.read_bytes()[:2000])
    for name, fragment in [("text.npz", "not a simulation result .npz, or a damaged one"),
                           ("foreign.npz", "not a simulation result oscarm can read"),
                           ("cut.npz", "damaged"), ("one.npy", "not an archive of arrays")]:
        with pytest.raises(FileProblem, match=fragment) as info:
            SimulationResult.load(tmp_path / name)
        assert "\n" not in str(info.value) and name in str(info.value)

    def broken(out, **arrays):
        out.write(b"PK half")
        raise OSError(28, "No space left on device")

    before = good.read_bytes()
    monkeypatch.setattr(np, "savez", broken)
    with pytest.raises(FileProblem, match="saving a simulation result.*No space left"):
        result.save(good)
    assert good.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cut.npz", "foreign.npz", "good.npz", "one.npy", "text.npz"]


def _umask() -> int:
    import os

    mask = os.umask(0)
    os.umask(mask)
    return mask
