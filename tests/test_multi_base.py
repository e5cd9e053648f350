"""Bases of several joints and revolute bases (issue 13, item 1, first part: the model).

References: numeric Pinocchio built independently from the same URDF (oscarm verify's checks:
M, nle, g, C, J, Jdot, rnea, aba, energy), the closed-form solution of the linear error
dynamics for a passive revolute base.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.linalg import expm

from oscarm.errors import InvalidValue, OscarmError
from oscarm.experiment import Experiment, Gains
from oscarm.simulation import Simulator
from oscarm.urdf import load_description, load_parameters

FIXTURES = Path(__file__).parent / "fixtures"
HEAVE_PITCH = FIXTURES / "heave_pitch_2r.toml"
PACKAGE_PARAMS = Path(__file__).parent.parent / "urdf" / "params"


def test_a_two_joint_base_is_read_from_the_base_table():
    params = load_parameters(HEAVE_PITCH)
    assert params.base_joints == ("heave", "pitch")
    assert params.base_actuated == (False, False) and params.base_excited == "heave"
    default = load_parameters()
    assert default.base_joints == ("x_b",) and default.base_actuated == (True,) and default.base_excited == "x_b"


def test_a_base_named_on_the_command_line_keeps_the_files_actuation():
    """--base-joint on a deck whose [base] is passive: a joint the file names keeps its flag (and
    its excitation); one it leaves out becomes an arm joint, actuated, which is warned by name."""
    from oscarm.errors import OscarmWarning

    deck = load_parameters(PACKAGE_PARAMS / "panda_on_deck.toml")
    assert deck.base_actuated == (False, False, False) and deck.base_excited == "heave"
    with pytest.warns(OscarmWarning, match=r"leaves out roll, passive in .*panda_on_deck.toml's \[base\]: it becomes an "
                                           r"actuated arm joint"):
        kept = deck.with_base_joints(["pitch", "heave"])
    assert kept.base_joints == ("pitch", "heave") and kept.base_actuated == (False, False) and kept.base_excited == "heave"
    default = load_parameters(PACKAGE_PARAMS / "default.toml")
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error", OscarmWarning)  # nothing passive is left out: no word
        moved = default.with_base_joints(["theta1"])
    assert moved.base_actuated == (True,) and moved.base_excited == "theta1"


@pytest.mark.slow
def test_the_dynamics_of_a_heave_and_pitch_base_match_pinocchio():
    from oscarm.verify import verify

    result = verify(load_description(HEAVE_PITCH), samples=10)
    assert result.passed and len(result.checks) >= 60


def _variant(tmp_path: Path, base: str, toml_edit=lambda s: s, xacro_edit=lambda s: s) -> Path:
    """A copy of the heave-pitch fixture with its [base] table replaced and its files edited."""
    text = HEAVE_PITCH.read_text()
    start, end = text.index("[base]"), text.index("[springs]")
    text = toml_edit(text[:start] + base + "\n\n" + text[end:])
    (tmp_path / "heave_pitch_2r.urdf.xacro").write_text(xacro_edit((FIXTURES / "heave_pitch_2r.urdf.xacro").read_text()))
    path = tmp_path / "model.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize("base, fragment", [
    ('[base]\njoints = ["heave", "theta1"]', "base joint 'theta1' comes after 'pitch', which is not a base joint"),
    ('[base]\njoints = ["heave", "tip_joint"]', "base joint 'tip_joint' is fixed, not prismatic or revolute"),
    ('[base]\njoints = ["heave", "nope"]', "no base joint 'nope'"),
    ('[base]\njoints = ["heave", "pitch"]\nactuated = [true]', "actuated needs one boolean per base joint"),
    ('[base]\njoints = ["heave", "pitch"]\nexcited = "theta1"', "unknown [base] excited joint 'theta1'"),
    ('[base]\njoints = ["heave", "heave"]', "one or more distinct joints"),
    ('[base]\nactuated = [false]', "or [base] joints = [\"A\", \"B\", ...], one of the two"),
    ('[base]\njoints = []', "[base] joints must be a list of joint names"),
    ('[base]\njoints = ["heave", "pitch"]\nactuated = []', "actuated must be a list of booleans, one per base joint"),
])
def test_bad_base_tables_are_one_line(tmp_path, base, fragment):
    path = _variant(tmp_path, base)
    with pytest.raises((InvalidValue, TypeError)) as info:
        load_description(path)
    assert fragment in str(info.value) and "\n" not in str(info.value)


def test_base_joint_and_a_base_table_are_alternatives(tmp_path):
    path = _variant(tmp_path, '[base]\njoints = ["heave", "pitch"]',
                    toml_edit=lambda s: s.replace('tip_frame = "tip"', 'tip_frame = "tip"\nbase_joint = "heave"'))
    with pytest.raises(InvalidValue, match="one of the two"):
        load_parameters(path)


def _exact_error(step: np.ndarray, t: np.ndarray, kp: float, kd: float, ki: float) -> np.ndarray:
    A = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-ki, -kp, -kd]])
    return np.array([expm(A * tk)[1, 1] * step for tk in t])


def test_a_passive_heave_and_pitch_base_holds_the_task_exactly():
    """Both base joints passive ([base] actuated = [false, false]), started off equilibrium: the
    task error is the closed-form linear one, no effort on either base joint, both move."""
    experiment = Experiment(horizon=2.0, mode="continuous", initial_base_offset=(0.005, 0.02))
    sim = Simulator(experiment, HEAVE_PITCH)
    assert sim.loop.passive_joints == ("heave", "pitch") and sim.loop.base_joints == ("heave", "pitch")
    result = sim.run(Gains.of(40.0, 10.0, 3.0))
    step = np.asarray(sim.experiment.step)
    t = np.arange(result.e.shape[1]) * experiment.T
    assert np.max(np.abs(result.e[0] - _exact_error(step, t, 40.0, 10.0, 3.0)) / np.abs(step)) <= 1e-9
    assert np.all(result.tau[0][:, :2] == 0.0)
    assert result.base.shape == (1, 2001, 2) and result.x_eq.shape == (1, 2)
    np.testing.assert_allclose(result.base[0, 0], [0.005, 0.02], atol=1e-15)  # the offsets, per joint
    assert np.all(np.abs(result.base[0]).max(axis=0) > 1e-3)
    summary = result.summary(0)
    assert set(summary["base_rms"]) == {"heave", "pitch"} and set(summary["base_peak"]) == {"heave", "pitch"}
    assert summary["base_peak"]["pitch"] == pytest.approx(np.abs(result.base[0, 1:, 1]).max(), rel=1e-12)


@pytest.mark.parametrize("actuated, options", [
    ("[false, false]", dict(mode="sampled", disturbance="impulse")),
    ("[false, false]", dict(mode="continuous")),
    ("[true, false]", dict(mode="continuous", disturbance="sine")),   # heave actuated, pitch passive
    ("[true, true]", dict(mode="sampled")),                           # the paper's kind of base, in two joints
], ids=["passive, sampled, impulse on heave", "passive, continuous", "mixed, continuous, sine", "actuated, sampled"])
def test_the_compiled_multi_joint_base_loop_equals_the_reference_loop(actuated, options, tmp_path):
    import oscarm
    from oscarm.runtime.reference_loop import simulate_reference

    params = _variant(tmp_path, f'[base]\njoints = ["heave", "pitch"]\nactuated = {actuated}\nexcited = "heave"')
    experiment = Experiment(horizon=0.3, initial_base_offset=(0.004, -0.01), initial_base_velocity=(0.0, 0.1),
                            **options)
    sim = Simulator(experiment, params)
    result = sim.run(Gains.of(40.0, 10.0, 3.0))
    assert sim.loop.passive_joints == tuple(j for j, a in zip(("heave", "pitch"), json.loads(actuated)) if not a)
    model = oscarm.compile_model(params, parametric=True)
    p = sim.description.params.vector()
    q0, v0 = result.q[0, 0], result.v[0, 0]
    s0 = np.concatenate([q0, v0, np.zeros(2), model.tip(q0, p=p)])
    bases = sim.loop.bases
    passive = tuple(sim.joint_names.index(j) for j in sim.loop.passive_joints)
    states, obs = simulate_reference(sim.experiment, result.gains[0], model, p, p, s0, result.H0[0], result.x_eq[0],
                                     bases, passive=passive, excited=sim.joint_names.index("heave"))
    ours = np.concatenate([result.q[0], result.v[0]], axis=1)
    assert np.max(np.abs(states[:, :8] - ours)) <= 1e-12 * max(1, np.abs(ours).max())
    for key in ("H", "e", "tau", "base"):
        assert np.max(np.abs(obs[key] - getattr(result, key)[0])) <= 1e-12 * max(1, np.abs(obs[key]).max()), key


def test_a_base_joint_beyond_its_bound_is_named(tmp_path):
    result = Simulator(Experiment(horizon=0.5, initial_base_offset=(0.0, 0.05), base_bound=(0.25, 0.03)),
                       HEAVE_PITCH).run(Gains.of(40.0, 10.0, 0.0))
    assert result.metrics["diverged"][0] and result.metrics["diverged_reason"][0] == "base_bound:pitch"
    with pytest.raises(InvalidValue, match="initial_base_offset needs one value or 2 .*heave, pitch.*got 3"):
        Simulator(Experiment(horizon=0.1, initial_base_offset=(0.0, 0.1, 0.2)), HEAVE_PITCH)  # before the build
    with pytest.raises(InvalidValue, match=r"base_bound needs one value or 1 \(one per base joint: x_b\), got 2"):
        Simulator(Experiment(horizon=0.1, base_bound=(0.1, 0.2)))


def test_a_multi_joint_base_study_and_the_cli(tmp_path, capsys):
    from test_bad_input import run_cli

    from oscarm.tuning.study import montecarlo, read_study

    sim = Simulator(Experiment(horizon=0.2), HEAVE_PITCH)
    table = read_study(montecarlo(6, 0.1, 0, simulator=sim, out=tmp_path / "mc").out)
    assert {"base_rms_heave", "base_rms_pitch", "base_peak_heave", "base_peak_pitch"} <= set(table.column_names)
    assert "base_rms" not in table.column_names
    # Each column's unit in the parts' metadata, by its joint's or axis' kind; the versions and build beside.
    import pyarrow.parquet as pq

    metadata = json.loads(pq.read_schema(next((tmp_path / "mc").glob("part-*.parquet"))).metadata[b"oscarm"])
    units = metadata["units"]
    assert (units["base_rms_heave"], units["base_rms_pitch"], units["effort_rms_heave"], units["effort_rms_pitch"]) == \
        ("m", "rad", "N", "N m")
    assert (units["rms_x"], units["Kp_x"], units["Ki_y"], units["settling_time_y"]) == ("m", "1/s^2", "1/s^3", "s")
    assert {c for c in table.column_names if c.startswith(("rms_", "base_", "effort_", "f_"))} <= set(units)
    assert [c for c in table.column_names if c.startswith("f_")] and all(
        units[c] == "1" for c in table.column_names if c.startswith("f_"))
    assert metadata["provenance"]["build"] == sim.loop.build_record and metadata["provenance"]["python"]
    code, out, err = run_cli(["simulate", "--params", str(HEAVE_PITCH), "--horizon", "0.2",
                              "--initial-base-offset", "0.004,0.01", "--json"], capsys)
    assert code == 0, err
    data = json.loads(out)
    assert set(data["base_rms"]) == {"heave", "pitch"} and data["passive_base_joints"] == ["heave", "pitch"]
    code, out, err = run_cli(["simulate", "--params", str(HEAVE_PITCH), "--horizon", "0.2",
                              "--initial-base-offset", "0.004,0.01"], capsys)
    assert code == 0, err
    assert f"base heave from equilibrium: RMS {data['base_rms']['heave']:.4g} m, peak {data['base_peak']['heave']:.4g} m" in out
    assert f"base pitch from equilibrium: RMS {data['base_rms']['pitch']:.4g} rad" in out


def _pitch_only(tmp_path: Path, stiffness: float = 200.0) -> Path:
    """The fixture with its heave joint fixed: a 2R arm on a passive, torsionally sprung pitch base."""
    return _variant(
        tmp_path, '[base]\njoints = ["pitch"]\nactuated = [false]',
        toml_edit=lambda s: s.replace('heave = "Kh"\n', "").replace('heave = "Ch"\n', "")
        .replace("value = 200.0", f"value = {stiffness}"),
        xacro_edit=lambda s: s.replace('<joint name="heave" type="prismatic">', '<joint name="heave" type="fixed">'))


def test_a_passive_revolute_base_holds_the_task_exactly(tmp_path, capsys):
    from test_bad_input import run_cli

    kp, kd, ki = 40.0, 10.0, 3.0
    experiment = Experiment(horizon=2.0, mode="continuous", initial_base_offset=0.02)  # rad
    sim = Simulator(experiment, _pitch_only(tmp_path))
    assert sim.loop.passive_joints == ("pitch",)
    result = sim.run(Gains.of(kp, kd, ki))
    step = np.asarray(sim.experiment.step)
    A = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-ki, -kp, -kd]])
    t = np.arange(result.e.shape[1]) * experiment.T
    exact = np.array([expm(A * tk)[1, 1] * step for tk in t])
    assert np.max(np.abs(result.e[0] - exact) / np.abs(step)) <= 1e-9
    assert np.all(result.tau[0][:, 0] == 0.0)
    assert np.abs(result.base[0]).max() > 1e-3  # the deck pitches (rad) while the tip holds
    code, out, err = run_cli(["simulate", "--params", str(tmp_path / "model.toml"), "--horizon", "0.1", "--json"], capsys)
    assert code == 0, err
    assert json.loads(out)["passive_base_joints"] == ["pitch"]


def test_a_torsional_spring_too_soft_for_the_arm_is_refused_in_one_line(tmp_path):
    with pytest.raises(OscarmError) as info:
        Simulator(Experiment(horizon=0.1), _pitch_only(tmp_path, stiffness=0.5)).run(Gains.of(40.0, 10.0, 0.0))
    message = str(info.value)
    assert "cannot hold the arm's weight" in message and "\n" not in message


def test_an_arm_hanging_below_a_soft_pitch_spring_has_its_stable_equilibrium(tmp_path):
    """The arm's weight stiffens the joint (it hangs below the pivot): a spring of 0.5 N m/rad,
    far softer than the weight's torque gradient, still has a stable equilibrium, which Newton
    finds (an iteration on the spring alone diverged there); the deck starts at rest in it."""
    path = _pitch_only(tmp_path, stiffness=0.5)
    path.write_text(path.read_text().replace("theta1 = 0.7853981633974483", "theta1 = -1.3")
                    .replace("theta2 = 1.5707963267948966", "theta2 = 0.6"))
    sim = Simulator(Experiment(horizon=0.2, mode="continuous"), path)
    result = sim.run(Gains.of(40.0, 10.0, 0.0))
    q0 = result.q[0, 0]
    g = sim.description.pinocchio_model()
    import pinocchio

    data = g.createData()
    torque = pinocchio.computeGeneralizedGravity(g, data, q0)[0] + 0.5 * q0[0]  # spring + weight at the pitch joint
    assert abs(torque) <= 1e-9 and not result.metrics["diverged"][0]


def test_each_plant_row_has_its_own_spring_equilibrium():
    """Per-design plant parameters: each row's base sits at its own K x + g = 0 (it used the first
    row's spring for all)."""
    from oscarm.urdf import load_parameters

    params = load_parameters()
    names = params.names
    rows = np.array([params.vector(), params.vector()])
    rows[1, names.index("Kb")] *= 2.0
    result = Simulator(Experiment(horizon=0.01)).run(Gains.default(2, 2), p_plant=rows)
    v = params.values()
    weight = (v["Mb"] + v["m1"] + v["m2"]) * v["g"]
    np.testing.assert_allclose(result.x_eq, [-weight / v["Kb"], -weight / (2 * v["Kb"])], rtol=1e-12)


def test_each_joint_of_a_base_of_several_is_graded_by_name(capsys, monkeypatch):
    """base_rms:<joint> is that joint's RMS motion, the run's own metric per design; plain
    base_rms on a base of two joints, or a joint that is not the base's, is one line naming
    what to write."""
    from test_bad_input import assert_one_line_error, run_cli

    from oscarm.tuning.sweeps import design_responses, sweep

    sim = Simulator(Experiment(horizon=0.3, initial_base_offset=(0.004, 0.01)), HEAVE_PITCH)
    gains = Gains.of([[20.0, 20.0], [60.0, 60.0]], [[8.0, 8.0], [14.0, 14.0]], 0.0)
    result = sim.run(gains, store_trajectories=False)
    rows = design_responses(sim, result, 0, ["base_rms:pitch", "base_rms:heave"])
    for k, row in enumerate(rows):
        assert row == {"base_rms:pitch": result.metrics["base_rms"][k, 1], "base_rms:heave": result.metrics["base_rms"][k, 0]}
    table = sweep("x", simulator=sim, responses=["rms", "base_rms:heave", "base_rms:pitch"])
    assert table.responses == ("rms", "base_rms:heave", "base_rms:pitch") and set(table.rank.values()) == {1, 2, 3}
    with pytest.raises(InvalidValue, match="grade each joint with base_rms:heave, base_rms:pitch"):
        design_responses(sim, result, 0, ["base_rms"])
    # Refused before any design runs.
    import oscarm.runtime.simulation

    def no_run(*args, **kwargs):
        raise AssertionError("a design ran")

    monkeypatch.setattr(oscarm.runtime.simulation.ClosedLoop, "run", no_run)
    assert_one_line_error(*run_cli(["sweep", "--params", str(HEAVE_PITCH), "--responses", "rms,base_rms:pich"], capsys),
                          "response 'base_rms:pich': 'pich' is not a base joint (heave, pitch) (did you mean 'pitch'?)")
