"""The start pose: named joints first (--q0, an experiment's initial_joints, the parameter file's
[initial]), then an automatic regular pose; bad poses refused in one line."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from test_bad_input import assert_one_line_error, run_cli

from oscarm import OscarmError
from oscarm.experiment import Experiment
from oscarm.runtime.simulation import POSE_MARGIN, POSE_REGULARITY, POSE_SAMPLES, POSE_SEED
from oscarm.simulation import Simulator
from oscarm.urdf import load_description

FIXTURES = Path(__file__).parent / "fixtures"


@pytest.fixture(scope="module")
def default():
    return Simulator()


@pytest.fixture(scope="module")
def planar3r_auto(tmp_path_factory):
    """The 3R fixture without its [initial] table: every arm joint is automatic."""
    text = (FIXTURES / "planar3r.toml").read_text()
    start, end = text.index("[initial]"), text.index("[parameters.l1]")
    path = tmp_path_factory.mktemp("auto") / "planar3r.toml"
    path.write_text(text[:start] + text[end:].replace('xacro = "', 'xacro = "', 1))
    path.write_text(path.read_text().replace('xacro = "planar3r.urdf.xacro"', f'xacro = "{FIXTURES / "planar3r.urdf.xacro"}"'))
    return Simulator(Experiment(), path)


def _pinocchio_sigma(description, q):
    """Singular values of the task Jacobian from numeric Pinocchio (independent of the kernel)."""
    model = description.pinocchio_model()
    data = model.createData()
    frame = model.getFrameId(description.params.tip_frame)
    pin.computeJointJacobians(model, data, q)
    pin.updateFramePlacements(model, data)
    J = pin.getFrameJacobian(model, data, frame, pin.LOCAL_WORLD_ALIGNED)[list(description.task_rows)]
    return np.linalg.svd(J, compute_uv=False)


def test_the_default_model_starts_where_the_paper_does(default):
    pose = default.loop.start_pose(default.experiment)
    assert pose.source == "params"
    assert dict(pose.q0) == {"theta1": np.pi / 4, "theta2": np.pi / 2}
    result = default.run(store_trajectories=True)
    np.testing.assert_array_equal(result.q[0, 0, 1:], [np.pi / 4, np.pi / 2])
    assert result.provenance["q0_source"] == "params"


def test_named_joints_win_over_the_parameter_file(default):
    pose = default.loop.start_pose(Experiment(initial_joints={"theta2": 1.2}))
    assert pose.source == "experiment"
    assert dict(pose.q0) == {"theta1": np.pi / 4, "theta2": 1.2}  # theta1 still from [initial]


def test_automatic_pose_is_the_midpoint_or_the_most_regular_seeded_draw(planar3r_auto):
    """The 3R's limits are symmetric, so the midpoint is the straight arm along x: singular
    (J loses its x row). The automatic pose is then the draw of largest sigma_min among 256
    seeded uniform draws in the limits shrunk by 10 %: recomputed here with Pinocchio's J."""
    loop = planar3r_auto.loop
    description = planar3r_auto.description
    pose = loop.start_pose(planar3r_auto.experiment, planar3r_auto.p_plant)
    assert pose.source == "auto"
    q_mid = np.zeros(4)
    sigma = _pinocchio_sigma(description, q_mid)
    assert sigma[-1] < POSE_REGULARITY * sigma[0]
    lower, upper = description.pinocchio_model().lowerPositionLimit, description.pinocchio_model().upperPositionLimit
    arm = [1, 2, 3]
    lo = lower[arm] + POSE_MARGIN * (upper[arm] - lower[arm])
    hi = upper[arm] - POSE_MARGIN * (upper[arm] - lower[arm])
    draws = np.random.default_rng(POSE_SEED).uniform(lo, hi, (POSE_SAMPLES, 3))
    best = max(draws, key=lambda d: _pinocchio_sigma(description, np.r_[0.0, d])[-1])
    np.testing.assert_allclose([pose.q0[n] for n in ("theta1", "theta2", "theta3")], best, rtol=0, atol=0)
    assert pose.sigma_min == pytest.approx(_pinocchio_sigma(description, np.r_[0.0, best])[-1], rel=1e-12)
    assert np.all((lo <= best) & (best <= hi))


def test_a_regular_midpoint_is_kept(planar3r_auto):
    """Fix theta1 and theta2 at a regular bend: theta3 alone is automatic, its midpoint 0 is
    regular there, so no search happens."""
    pose = planar3r_auto.loop.start_pose(Experiment(initial_joints={"theta1": 0.3, "theta2": 1.0}),
                                         planar3r_auto.p_plant)
    assert dict(pose.q0) == {"theta1": 0.3, "theta2": 1.0, "theta3": 0.0}
    assert pose.sigma_min >= POSE_REGULARITY * pose.sigma_max


def test_cli_reports_the_pose_and_its_source(capsys, tmp_path):
    code, out, err = run_cli(["simulate", "--json", "--horizon", "0.2", "--q0", "theta1=0.6"], capsys)
    assert code == 0, err
    data = json.loads(out)
    assert data["q0"] == {"theta1": 0.6, "theta2": np.pi / 2} and data["q0_source"] == "flag"
    config = tmp_path / "pose.toml"
    config.write_text("[experiment]\nhorizon = 0.2\ninitial_joints = {theta2 = 1.0}\n")
    code, out, _ = run_cli(["simulate", "--json", "--config", str(config), "--q0", "theta1=0.6"], capsys)
    data = json.loads(out)
    assert data["q0"] == {"theta1": 0.6, "theta2": 1.0} and data["q0_source"] == "flag"
    code, out, _ = run_cli(["simulate", "--json", "--config", str(config)], capsys)
    assert json.loads(out)["q0_source"] == "config"
    code, out, _ = run_cli(["simulate", "--json", "--horizon", "0.2"], capsys)
    assert json.loads(out)["q0_source"] == "params"


@pytest.mark.parametrize("q0, fragment", [
    ("theta1=0,theta2=0", "the start pose is singular: J has rank 1 < 2 there, sigma_min = 0"),
    ("elbow=1.0", "names 'elbow', which is not a joint"),
    ("x_b=0.01", "names the base joint 'x_b'"),
    ("theta2=4.0", "puts theta2 at 4, outside its limits"),
    ("theta1", "--q0 expects NAME=VALUE"),
])
def test_bad_start_poses_are_refused_in_one_line(q0, fragment, capsys):
    assert_one_line_error(*run_cli(["simulate", "--q0", q0], capsys), fragment)


def test_a_misspelt_start_joint_from_python_is_a_value_error_naming_the_nearest():
    from oscarm.errors import InvalidValue
    from oscarm.simulation import Simulator

    sim = Simulator(Experiment(horizon=0.01))
    with pytest.raises(InvalidValue, match=r"initial_joints names 'theta22', which is not a joint \(did you mean "
                                           r"'theta2'\?\)") as info:
        sim.loop.run(experiment=Experiment(horizon=0.01, initial_joints={"theta22": 0.5}))
    assert isinstance(info.value, ValueError)


def test_sweep_and_tune_take_the_start_pose(capsys):
    code, out, err = run_cli(["sweep", "--json", "--q0", "theta1=0,theta2=0"], capsys)
    assert code == 2 and "singular" in err
    code, out, err = run_cli(["tune", "--json", "--axis", "x", "--q0", "theta1=0,theta2=0"], capsys)
    assert code == 2 and "singular" in err


def test_the_parameter_file_table_is_checked(tmp_path):
    from oscarm.urdf.params import DEFAULT_PARAMS

    text = DEFAULT_PARAMS.read_text().replace('xacro = "../', f'xacro = "{DEFAULT_PARAMS.parent.parent}/')
    for bad, fragment in (("theta9 = 1.0", "[initial] names 'theta9', which is not a joint"),
                          ("x_b = 0.0", "[initial] names the base joint 'x_b'")):
        path = tmp_path / "p.toml"
        path.write_text(text.replace("theta2 = 1.5707963267948966", f"theta2 = 1.5707963267948966\n{bad}"))
        with pytest.raises(OscarmError, match=fragment.replace("[", r"\[").replace("]", r"\]")):
            load_description(path)
