"""A user's own robot (a planar 3R arm on a slider, nq = 4) through generate, eval, simulate, sweep."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from test_bad_input import assert_one_line_error, run_cli

from oscarm.urdf import load_description

FIXTURES = Path(__file__).parent / "fixtures"
PARAMS = FIXTURES / "planar3r.toml"
URDF = FIXTURES / "planar3r.urdf.xacro"
OWN = ["--params", str(PARAMS), "--urdf", str(URDF), "--base-joint", "slider", "--tip-frame", "hand"]


def test_generate_and_eval_match_pinocchio(capsys):
    code, out, _ = run_cli(["generate", *OWN, "--json"], capsys)
    assert code == 0 and "planar3r" in json.loads(out)["folder"]
    q = np.array([0.01, 0.5, -0.4, 0.9])
    v = np.array([0.1, -0.3, 0.2, 0.5])
    code, out, _ = run_cli(["eval", *OWN, "--q", ",".join(map(str, q)), "--v", ",".join(map(str, v)), "--json"], capsys)
    data = json.loads(out)
    assert data["joint_names"] == ["slider", "theta1", "theta2", "theta3"]
    model = load_description(PARAMS).pinocchio_model()
    d = model.createData()
    M = pin.crba(model, d, q)
    np.testing.assert_allclose(data["M"], np.triu(M) + np.triu(M, 1).T, atol=1e-12)
    np.testing.assert_allclose(data["nle"], pin.nonLinearEffects(model, d, q, v), atol=1e-12)
    assert np.array(data["J"]).shape == (2, 4)
    p = load_description(PARAMS).params.values()
    angles = np.cumsum(q[1:])
    tip = [np.sum([p["l1"], p["l2"], p["l3"]] * np.cos(angles)), q[0] + np.sum([p["l1"], p["l2"], p["l3"]] * np.sin(angles))]
    np.testing.assert_allclose(data["tip"], tip, atol=1e-15)


def test_simulate_the_own_robot_tracks_like_the_closed_form(capsys):
    """Exact CCTC makes the error dynamics robot-independent: the 3R arm's RMS equals the 2R's."""
    code, out, _ = run_cli(["simulate", *OWN, "--json", "--mode", "continuous"], capsys)
    own = json.loads(out)
    code, out, _ = run_cli(["simulate", "--json", "--mode", "continuous"], capsys)
    default = json.loads(out)
    for axis in ("x", "y"):
        assert own[axis]["rms"] == pytest.approx(default[axis]["rms"], rel=1e-8)
    assert own["diverged"] is False


def test_sweep_the_own_robot(capsys):
    code, out, _ = run_cli(["sweep", *OWN, "--json"], capsys)
    assert code == 0
    assert json.loads(out)["rank"] == {"Kd": 1, "Kp": 2, "Ki": 3}


def test_own_robot_errors_name_the_culprit(capsys):
    assert_one_line_error(*run_cli(["generate", *OWN[:4], "--tip-frame", "claw"], capsys), "no tip frame (link) 'claw'")
    assert_one_line_error(*run_cli(["generate", *OWN[:4], "--base-joint", "theta1"], capsys),
                          "base joint 'theta1' comes after 'slider', which is not a base joint")
    assert_one_line_error(*run_cli(["generate", "--params", str(PARAMS), "--urdf", "missing.urdf"], capsys),
                          "cannot read URDF/xacro file")
