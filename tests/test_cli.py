"""The CLI's successful paths: eval's JSON against the Python API, both vector-option forms."""

from __future__ import annotations

import json

import numpy as np
import pinocchio as pin

from oscarm.cli import main


def _eval(args, capsys):
    assert main(["eval", *args, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_eval_json_has_every_term_in_model_order(capsys, default_case):
    q = np.array([-0.05, 0.7, 1.2])
    v = np.array([0.3, -1.0, 2.0])
    out = _eval(["--q", ",".join(map(str, q.tolist())), "--v", ",".join(map(str, v.tolist()))], capsys)
    assert out["joint_names"] == ["x_b", "theta1", "theta2"]
    keys = {"joint_names", "q", "v", "M", "nle", "g", "C", "K", "D", "J", "Jdot", "tip", "tip_placement"}
    assert set(out) == keys
    shapes = {"M": (3, 3), "nle": (3,), "g": (3,), "C": (3, 3), "K": (3, 3), "D": (3, 3),
              "J": (2, 3), "Jdot": (2, 3), "tip": (2,), "tip_placement": (4, 4)}
    for key, shape in shapes.items():
        assert np.array(out[key]).shape == shape, key
    model = default_case.pin_model
    data = model.createData()
    np.testing.assert_allclose(out["nle"], pin.nonLinearEffects(model, data, q, v), atol=1e-12)
    # Eq. 30, literally: x2 = a1 c1 + a2 c12, y2 = a1 s1 + a2 s12 + x_b.
    p = default_case.description.params.values()
    x2 = p["a1"] * np.cos(q[1]) + p["a2"] * np.cos(q[1] + q[2])
    y2 = p["a1"] * np.sin(q[1]) + p["a2"] * np.sin(q[1] + q[2]) + q[0]
    np.testing.assert_allclose(out["tip"], [x2, y2], atol=1e-15)


def test_vector_options_accept_both_forms(capsys):
    a = _eval(["--q=-0.5,1,0"], capsys)
    b = _eval(["--q", "-0.5,1,0"], capsys)
    assert a == b
    assert a["q"] == [-0.5, 1.0, 0.0] and a["v"] == [0.0, 0.0, 0.0]


def test_eval_set_changes_the_model(capsys):
    a = _eval(["--q", "0,0.5,0.5"], capsys)
    b = _eval(["--q", "0,0.5,0.5", "--set", "Mb=4"], capsys)
    assert b["M"][0][0] - a["M"][0][0] == 2.0


def test_every_verb_that_runs_something_has_json_and_quiet():
    from oscarm.cli import build_parser

    parser = build_parser()
    verbs = parser._subparsers._group_actions[0].choices
    assert set(verbs) == {"generate", "eval", "verify", "simulate", "sweep", "gra", "tune", "reproduce", "bench", "clean",
                          "grid", "montecarlo"}
    for name, sub in verbs.items():
        options = {o for a in sub._actions for o in a.option_strings}
        if name != "bench":
            assert {"--json", "--quiet"} <= options, name
        if name in ("simulate", "sweep", "tune", "reproduce"):
            assert "--config" in options, name


def test_quiet_prints_nothing(capsys):
    for args in (["generate", "--quiet"], ["eval", "--q", "0,0.5,0.5", "--quiet"], ["simulate", "--quiet"],
                 ["sweep", "--quiet"]):
        assert main(args) == 0
        assert capsys.readouterr().out == "", args
