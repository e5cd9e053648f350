"""Orientation task axes rx, ry, rz (README, "Orientation tasks").

References: numeric Pinocchio's frame Jacobian and its time variation (LOCAL_WORLD_ALIGNED) and
its exp3/log3, finite differences of the tip's orientation (SciPy's rotations), the closed form
of the linear error dynamics e'' + Kd e' + Kp e + Ki eps = 0 (a matrix exponential), and the
plain-Python reference loop (runtime/reference_loop.py) for the compiled kernel.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.linalg import expm
from scipy.spatial.transform import Rotation
from test_bad_input import assert_one_line_error, run_cli

import oscarm
from oscarm.errors import InvalidValue
from oscarm.experiment import Experiment, Gains
from oscarm.runtime.reference_loop import simulate_reference
from oscarm.simulation import Simulator
from oscarm.urdf import frame_index, load_description

FIXTURES = Path(__file__).parent / "fixtures"
POSE = ["x", "y", "z", "rx", "ry", "rz"]


def with_task_axes(folder: Path, fixture: str, axes: list[str]) -> str:
    """A copy of a fixture's parameter file with other task axes (its xacro where it was)."""
    text = (FIXTURES / f"{fixture}.toml").read_text()
    xacro = text.split('xacro = "', 1)[1].split('"', 1)[0]
    old_axes = text.split("task_axes = ", 1)[1].split("\n", 1)[0]
    text = text.replace(f'xacro = "{xacro}"', f'xacro = "{FIXTURES / xacro}"', 1)
    text = text.replace(f"task_axes = {old_axes}", f"task_axes = {json.dumps(axes)}", 1)
    path = folder / f"{fixture}_{'_'.join(axes)}.toml"
    path.write_text(text)
    return str(path)


@pytest.fixture(scope="module")
def ur5_pose(tmp_path_factory) -> str:
    """The UR5 on its slider holding a 6-D tool pose (7 coordinates: one redundant)."""
    return with_task_axes(tmp_path_factory.mktemp("ur5_pose"), "ur5", POSE)


@pytest.fixture(scope="module")
def planar_rz(tmp_path_factory) -> str:
    """The planar 3R on its slider tracking x, y and the hand's angle about z."""
    return with_task_axes(tmp_path_factory.mktemp("planar_rz"), "planar3r", ["x", "y", "rz"])


def _linear_error(step, Kp, Kd, Ki, t) -> np.ndarray:
    """e(t) per axis of e'' + Kd e' + Kp e + Ki eps = 0 from (eps, e, e') = (0, step, 0), exactly."""
    out = np.empty((len(t), len(step)))
    for a in range(len(step)):
        A = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-Ki[a], -Kp[a], -Kd[a]]])
        out[:, a] = [expm(A * tk)[1, 1] * step[a] for tk in t]
    return out


def test_angular_rows_of_J_and_Jdot_match_pinocchio_and_finite_differences(ur5_pose):
    description = load_description(ur5_pose)
    model = oscarm.compile_model(ur5_pose, parametric=True)  # the reference loop's model too: one build
    p = description.params.vector()
    pin_model = description.pinocchio_model()
    data = pin_model.createData()
    frame = frame_index(pin_model, "tool0")
    import pinocchio as pin

    rng = np.random.default_rng(7)
    h = 1e-6
    for _ in range(5):
        q = rng.uniform(-np.pi, np.pi, description.nq)
        q[0] = rng.uniform(-0.05, 0.05)
        v = rng.uniform(-1, 1, description.nq)
        J, Jdot = model.J(q, p=p), model.Jdot(q, v, p=p)
        assert J.shape == (6, description.nq) and model.tip(q, p=p).shape == (3,)  # tip: the position rows
        np.testing.assert_allclose(J, pin.computeFrameJacobian(pin_model, data, q, frame, pin.LOCAL_WORLD_ALIGNED),
                                   rtol=0, atol=1e-12)
        pin.computeJointJacobiansTimeVariation(pin_model, data, q, v)
        np.testing.assert_allclose(Jdot, pin.getFrameJacobianTimeVariation(pin_model, data, frame, pin.LOCAL_WORLD_ALIGNED),
                                   rtol=0, atol=1e-12)
        for i in range(description.nq):
            dq = np.zeros(description.nq)
            dq[i] = h
            ahead, behind = model.tip_placement(q + dq, p=p)[:3, :3], model.tip_placement(q - dq, p=p)[:3, :3]
            omega = Rotation.from_matrix(ahead @ behind.T).as_rotvec() / (2 * h)
            np.testing.assert_allclose(J[3:, i], omega, rtol=0, atol=1e-7)
        np.testing.assert_allclose(Jdot, (model.J(q + h * v, p=p) - model.J(q - h * v, p=p)) / (2 * h), rtol=0, atol=1e-7)
        # Jdot v without Jdot (the closed loop's), the angular rows included.
        np.testing.assert_allclose(model.Jdotv(q, v, p=p), Jdot @ v, rtol=0, atol=1e-12)


def test_a_planar_arm_tracks_its_hand_angle_with_the_linear_error_dynamics(planar_rz):
    """About one fixed axis the rotation vector is the angle itself, so on a planar arm the rz
    row obeys the same exact error dynamics as the position rows."""
    experiment = Experiment(horizon=2.0, mode="continuous", step=(0.01, 0.02, 0.3))
    sim = Simulator(experiment, planar_rz)
    result = sim.run(Gains.of(40.0, 10.0, 3.0, m=3))
    t = np.arange(result.e.shape[1]) * experiment.T
    expected = _linear_error([0.01, 0.02, 0.3], [40] * 3, [10] * 3, [3] * 3, t)
    assert np.max(np.abs(result.e[0] - expected) / np.array([0.01, 0.02, 0.3])) <= 1e-9
    assert result.H0[0, 2] == 0.0  # measured from the start orientation
    assert result.metrics["rms"][0, 2] > 0 and not result.metrics["diverged"][0]


def test_holding_the_start_orientation_is_the_default(planar_rz):
    """No step about rz by default: the hand keeps its start angle while the tip moves (exactly,
    in continuous mode: a zero initial error stays zero)."""
    sim = Simulator(Experiment(horizon=0.5, mode="continuous", reference="quintic", move_time=0.3), planar_rz)
    result = sim.run(Gains.of(40.0, 10.0, 3.0, m=3))
    assert sim.experiment.step[2] == 0.0
    assert np.abs(result.e[0, :, 2]).max() <= 1e-12 and np.abs(result.H[0, :, 2]).max() <= 1e-12
    assert np.abs(result.H[0, -1, :2] - result.H0[0, :2] - sim.experiment.step[:2]).max() <= 1e-3


KP6, KD6, KI6 = [40, 40, 40, 25, 60, 40], [10, 10, 10, 8, 14, 12], [0, 0, 0, 0, 0, 0]
STEP6 = (0.01, 0.02, -0.01, 0.2, -0.3, 0.4)


@pytest.fixture(scope="module")
def ur5_run(ur5_pose):
    experiment = Experiment(horizon=1.5, mode="continuous", step=STEP6)
    sim = Simulator(experiment, ur5_pose)
    return sim, sim.run(Gains.of(KP6, KD6, KI6, m=6))


def test_a_6d_tool_pose_position_rows_exact_orientation_converges(ur5_run, ur5_pose):
    """Different gains per rotational axis turn the error's axis, so the rotational rows are not
    linear (the exact dynamics are claimed for position rows only), yet they converge; the
    observed orientation error is log(R_d R^T) of the true pose, recomputed here with Pinocchio."""
    import pinocchio as pin

    sim, result = ur5_run
    t = np.arange(result.e.shape[1]) * sim.experiment.T
    expected = _linear_error(STEP6, KP6, KD6, KI6, t)
    position = np.abs(result.e[0, :, :3] - expected[:, :3]) / np.abs(STEP6[:3])
    assert position.max() <= 1e-9
    rotation_gap = np.abs(result.e[0, :, 3:] - expected[:, 3:]).max()
    assert rotation_gap > 1e-6  # not the linear solution: the error's axis turns
    assert np.all(np.abs(result.e[0, -1, 3:]) <= 0.01 * np.abs(STEP6[3:]))
    description = load_description(ur5_pose)
    pin_model, data = description.pinocchio_model(), None
    data = pin_model.createData()
    frame = frame_index(pin_model, "tool0")

    def orientation(q):
        pin.framesForwardKinematics(pin_model, data, q)
        return data.oMf[frame].rotation.copy()

    R0 = orientation(result.q[0, 0])
    for k in (0, 50, 200, len(t) - 1):
        R = orientation(result.q[0, k])
        R_d = pin.exp3(result.Hd[0, k, 3:]) @ R0
        np.testing.assert_allclose(result.e[0, k, 3:], pin.log3(R_d @ R.T), rtol=0, atol=1e-12)
        np.testing.assert_allclose(result.H[0, k, 3:], pin.log3(R @ R0.T), rtol=0, atol=1e-12)


def _against_reference(sim, result, gains_width):
    model = oscarm.compile_model(sim.description.params, parametric=True)
    p = sim.description.params.vector()
    q0, v0 = result.q[0, 0], result.v[0, 0]
    m = len(sim.task_axes)
    yf = result.H0[0] if sim.experiment.controller == "zn" else np.zeros(m)
    s0 = np.concatenate([q0, v0, np.zeros(m), yf])
    states, obs = simulate_reference(sim.experiment, result.gains[0], model, p, p, s0, result.H0[0], result.x_eq[0], 0)
    nq = len(q0)
    ours = np.concatenate([result.q[0], result.v[0]], axis=1)
    assert np.max(np.abs(states[:, :2 * nq] - ours)) <= 1e-12 * max(1, np.abs(ours).max())
    for key in ("H", "Hd", "e", "tau"):
        assert np.max(np.abs(obs[key] - getattr(result, key)[0])) <= 1e-12 * max(1, np.abs(obs[key]).max()), key


def test_the_compiled_6d_loop_equals_the_reference_loop(ur5_run):
    sim, result = ur5_run
    short = Simulator(Experiment(horizon=0.1, mode="continuous", step=STEP6), sim.description.params)
    _against_reference(short, short.run(Gains.of(KP6, KD6, KI6, m=6)), 6)


@pytest.mark.parametrize("options", [
    dict(mode="sampled", reference="quintic", move_time=0.2, pseudo_inverse="dls", null_space_gain=1.0),
    dict(mode="sampled", controller="zn"),
    dict(mode="continuous", passive_base=True, initial_base_offset=0.003),
], ids=["sampled quintic dls null space", "sampled ZN", "continuous passive base"])
def test_the_compiled_loop_with_an_angle_row_equals_the_reference_loop(planar_rz, options):
    sim = Simulator(Experiment(horizon=0.3, step=(0.01, 0.02, 0.3), **options), planar_rz)
    _against_reference(sim, sim.run(Gains.of(40.0, 10.0, 3.0, m=3) if options.get("controller") != "zn" else None), 3)


def test_rotational_axes_in_the_outputs_are_in_radians(planar_rz, tmp_path, capsys):
    out = tmp_path / "run"
    code, stdout, _ = run_cli(["simulate", "--params", planar_rz, "--step", "0.01,0.02,0.3", "--horizon", "0.5",
                               "--out", str(out), "--json"], capsys)
    assert code == 0
    summary = json.loads(stdout)
    assert set(summary) >= {"x", "y", "rz"}
    with open(out / "trajectory.csv") as fh:
        header = next(csv.reader(fh))
    assert {"H_rz [rad]", "Hd_rz [rad]", "e_rz [rad]", "e_x [m]"} <= set(header)


def test_a_rotational_axis_named_twice_is_one_line(tmp_path, capsys):
    path = with_task_axes(tmp_path, "planar3r", ["x", "rz", "rz"])
    assert_one_line_error(*run_cli(["simulate", "--params", path], capsys), "task_axes names rz twice")


def test_an_unknown_axis_lists_the_known_ones(tmp_path, capsys):
    path = with_task_axes(tmp_path, "planar3r", ["x", "yaw"])
    assert_one_line_error(*run_cli(["simulate", "--params", path], capsys), "x, y, z, rx, ry, rz")


def test_circles_are_drawn_by_position_axes():
    axes = ("rz", "x", "y")
    assert Experiment(reference="circle").resolve(axes).circle_axes == ("x", "y")
    with pytest.raises(InvalidValue, match="rotational axis 'rz'") as info:
        Experiment(reference="circle", circle_axes=("x", "rz")).resolve(axes)
    assert "\n" not in str(info.value)
    with pytest.raises(InvalidValue, match="two position task axes"):
        Experiment(reference="circle").resolve(("x", "rz"))
    assert Experiment().resolve(axes).step == (0.0, 0.0145, 0.0329)  # 0 rad about rz by default


def test_a_rotational_axis_is_graded_in_radians_and_an_unmoved_one_is_flagged(planar_rz, tmp_path, capsys):
    """sweep and tune on rz: the grey table's x_j and tune's rows say rad; an axis with no step
    (rz's default is 0 rad) is graded on what the other axes couple into it, and both say so."""
    config = tmp_path / "short.toml"
    config.write_text("[experiment]\nhorizon = 0.5\n")
    code, out, err = run_cli(["sweep", "--params", planar_rz, "--config", str(config), "--axis", "rz"], capsys)
    assert code == 0, err
    assert "| family | design | x_j [rad] |" in out
    assert "oscarm: warning: task axis 'rz' does not move (its step is 0 rad" in err
    # Under a disturbance the residue is the rejection being graded: no warning.
    pushed = tmp_path / "pushed.toml"
    pushed.write_text('[experiment]\nhorizon = 0.5\ndisturbance = "impulse"\n')
    code, out, err = run_cli(["sweep", "--params", planar_rz, "--config", str(pushed), "--axis", "rz"], capsys)
    assert code == 0 and "does not move" not in err, err
    moved = tmp_path / "moved.toml"
    moved.write_text("[experiment]\nhorizon = 0.5\nstep = [0.01, 0.02, 0.3]\n")
    code, out, err = run_cli(["sweep", "--params", planar_rz, "--config", str(moved), "--axis", "rz"], capsys)
    assert code == 0 and "does not move" not in err and "x_j [rad]" in out
    code, out, err = run_cli(["tune", "--params", planar_rz, "--config", str(moved), "--axis", "x,rz"], capsys)
    assert code == 0, err
    rows = [line.split() for line in out.splitlines() if line.split()[:1] in (["x"], ["rz"])]
    assert rows and all(row[-1] == ("rad" if row[0] == "rz" else "m") for row in rows)
    assert "paper (Kp, Kd, Ki)" not in out  # the paper's sequence is the 2R's
