"""A real arm through every verb: the UR5 of example-robot-data, its URDF unmodified, on a
spring-mounted slider (tests/fixtures/ur5.toml). `make test` installs example-robot-data.

Its kernels are built once per test session (the session's generated folder) and shared."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from test_bad_input import run_cli

from oscarm import OscarmError
from oscarm.urdf.packages import package_share

try:
    package_share("example-robot-data")
except OscarmError:  # pragma: no cover - `make test` installs it
    pytest.skip("example-robot-data is not installed (`make test` installs it)", allow_module_level=True)

UR5 = str(Path(__file__).parent / "fixtures" / "ur5.toml")
pytestmark = pytest.mark.slow


def _json(args, capsys):
    code, out, err = run_cli([*args, "--params", UR5, "--json"], capsys)
    assert code == 0, err
    return json.loads(out)


def test_ur5_generate_and_eval_match_pinocchio(capsys):
    from oscarm.urdf import load_description

    generated = _json(["generate"], capsys)
    assert Path(generated["folder"]).name.endswith(generated["hash"])
    q = [0.01, 0.3, -1.1, 1.4, -1.7, -1.2, 0.5]
    v = [0.05, -0.2, 0.3, 0.1, -0.4, 0.2, 0.6]
    terms = _json(["eval", "--q", ",".join(map(str, q)), "--v", ",".join(map(str, v))], capsys)
    model = load_description(UR5).pinocchio_model()
    data = model.createData()
    assert terms["joint_names"] == list(model.names)[1:] and len(q) == model.nq == 7
    M = pin.crba(model, data, np.array(q))
    np.testing.assert_allclose(terms["M"], np.triu(M) + np.triu(M, 1).T, rtol=0, atol=1e-12)
    np.testing.assert_allclose(terms["nle"], pin.nonLinearEffects(model, data, np.array(q), np.array(v)), rtol=0, atol=1e-11)


def test_ur5_tracks_like_the_2r_in_continuous_mode(capsys):
    """With exact CCTC the task error obeys Eq. 21 whatever the robot: the UR5's RMS equals the
    planar 2R's to 1e-6."""
    ur5 = _json(["simulate", "--mode", "continuous"], capsys)
    code, out, _ = run_cli(["simulate", "--mode", "continuous", "--json"], capsys)
    planar = json.loads(out)
    for axis in ("x", "y"):
        assert ur5[axis]["rms"] == pytest.approx(planar[axis]["rms"], rel=1e-6)
    assert ur5["q0_source"] == "params" and not ur5["diverged"]


def test_ur5_simulate_sweep_tune_and_zn(capsys):
    sampled = _json(["simulate"], capsys)  # no config file: the start pose comes from ur5.toml
    assert not sampled["diverged"] and len(sampled["q0"]) == 6
    table = _json(["sweep", "--axis", "x"], capsys)
    assert table["rank"] == {"Kd": 1, "Kp": 2, "Ki": 3}
    tuned = _json(["tune", "--axis", "x", "--zn"], capsys)
    assert [s["tuned"] for s in tuned["steps"]] == [None, "Kd", "Kp", "Ki"]
    rms = [s["rms"] for s in tuned["steps"]]
    assert all(b <= a for a, b in zip(rms, rms[1:]))
    zn = tuned["ziegler_nichols_comparison"]
    assert set(zn["grey"]["metrics"]["effort_rms"]) == {"slider", "shoulder_pan_joint", "shoulder_lift_joint",
                                                       "elbow_joint", "wrist_1_joint", "wrist_2_joint", "wrist_3_joint"}
    assert zn["grey"]["metrics"]["x"]["rms"] < zn["ziegler_nichols"]["metrics"]["x"]["rms"]


def test_ur5_verify(capsys):
    data = _json(["verify", "--samples", "20"], capsys)
    assert data["passed"] and {c["variant"] for c in data["checks"]} == {"baked", "parametric"}


PANDA = str(Path(__file__).parent / "fixtures" / "panda.toml")


def test_panda_with_its_hand_honours_the_mimic_finger(capsys):
    """Pinocchio builds the second finger as a mimic joint: 9 coordinates (slider, 7 joints, one
    finger); M and nle equal Pinocchio's mimic model's; the kernel (baked: the carriage merges
    non-affinely with the first link) tracks like the 2R in continuous mode."""
    from oscarm.urdf import load_description

    code, out, err = run_cli(["eval", "--params", PANDA, "--json", "--q", "0.01,0.1,-0.7,0.05,-2.3,0.1,1.5,0.8,0.03"],
                             capsys)
    assert code == 0, err
    terms = json.loads(out)
    assert terms["joint_names"][-1] == "panda_finger_joint1" and len(terms["joint_names"]) == 9
    description = load_description(PANDA)
    model = pin.buildModelFromXML(description.urdf_xml, mimic=True)
    model.gravity.linear = np.array([0.0, 0.0, -9.81])
    data = model.createData()
    q = np.array(terms["q"])
    M = pin.crba(model, data, q)
    np.testing.assert_allclose(terms["M"], np.triu(M) + np.triu(M, 1).T, rtol=0, atol=1e-12)
    np.testing.assert_allclose(terms["nle"], pin.nonLinearEffects(model, data, q, np.zeros(9)), rtol=0, atol=1e-11)
    verified = json.loads(run_cli(["verify", "--params", PANDA, "--samples", "8", "--json"], capsys)[1])
    assert verified["passed"] and "not affine" in verified["skipped"][0]
    simulated = json.loads(run_cli(["simulate", "--params", PANDA, "--mode", "continuous", "--json"], capsys)[1])
    planar = json.loads(run_cli(["simulate", "--mode", "continuous", "--json"], capsys)[1])
    assert simulated["variant"] == "baked" and not simulated["diverged"]
    assert simulated["x"]["rms"] == pytest.approx(planar["x"]["rms"], rel=1e-6)


def test_right_angle_residue_is_read_as_zero_and_nothing_else_moves():
    """The Panda's rpy = +-pi/2 joints leave entries of 2.2e-16 in their rotations: oscarm's
    model has exact zeros there and is otherwise Pinocchio's reading of the same URDF; the
    UR5's 4.9e-12 (its URDF prints pi/2 to 11 digits: data, not residue) stay."""
    from oscarm.urdf import load_description
    from oscarm.urdf.description import ROTATION_RESIDUE

    for params, expected_zeroed in ((PANDA, 12), (UR5, 0)):
        description = load_description(params)
        ours, raw = description.pinocchio_model(mimic=False), pin.buildModelFromXML(description.urdf_xml, mimic=False)
        zeroed = 0
        placements = [(ours.jointPlacements[j], raw.jointPlacements[j], True) for j in range(1, ours.njoints)]
        placements += [(ours.frames[f].placement, raw.frames[f].placement, False) for f in range(ours.nframes)]
        for mine, theirs, joint in placements:
            np.testing.assert_array_equal(mine.translation, theirs.translation)
            changed = mine.rotation != theirs.rotation
            assert np.all(np.abs(theirs.rotation[changed]) <= ROTATION_RESIDUE) and np.all(mine.rotation[changed] == 0)
            zeroed += int(changed.sum()) if joint else 0
        assert zeroed == expected_zeroed, params


def test_generate_closed_loop_builds_the_kernel_simulate_builds(capsys):
    """The Panda's parameters do not all enter affinely (its carriage merges with the first
    link): `generate --closed-loop` builds the baked kernel simulate runs (the same folder),
    and with --parametric refuses in one line naming why."""
    from test_bad_input import assert_one_line_error

    from oscarm.experiment import Experiment
    from oscarm.simulation import Simulator

    code, out, err = run_cli(["generate", "--closed-loop", "--mode", "continuous", "--params", PANDA, "--json"], capsys)
    assert code == 0, err
    sim = Simulator(Experiment(mode="continuous"), PANDA)
    assert not sim.loop.parametric and Path(json.loads(out)["folder"]) == sim.loop.folder
    assert_one_line_error(*run_cli(["generate", "--closed-loop", "--parametric", "--mode", "continuous", "--params", PANDA],
                                   capsys), "not affine")
