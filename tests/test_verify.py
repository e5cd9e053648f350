"""`oscarm verify` on every fixture: the generated code against numeric Pinocchio and the
properties of dynamics, for the user's own model; a check that fails is reported and exits 1."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from test_bad_input import assert_one_line_error, run_cli

import oscarm.verify as verify_module
from oscarm.urdf import load_description

FIXTURES = Path(__file__).parent / "fixtures"
CHECK_KEYS = {"function", "variant", "check", "max_abs_error", "max_rel_error", "tolerance", "passed"}


@pytest.mark.parametrize("params", [None, "planar3r.toml", "spatial3r.toml", "skewed_arm.toml"])
def test_verify_passes_on_every_fixture(params, capsys):
    args = ["verify", "--samples", "12", "--json"] + (["--params", str(FIXTURES / params)] if params else [])
    code, out, err = run_cli(args, capsys)
    data = json.loads(out)
    assert code == 0, [c for c in data["checks"] if not c["passed"]]
    assert set(data) == {"model", "checks", "skipped", "passed"} and data["passed"] is True
    assert all(set(c) == CHECK_KEYS for c in data["checks"])
    functions = {c["function"] for c in data["checks"] if c["check"].startswith("against Pinocchio")}
    assert functions == {"M", "nle", "g", "C", "K", "D", "J", "Jdot", "Jdotv", "tip", "tip_placement", "rnea", "aba", "energy",
                         "terms"}
    variants = {c["variant"] for c in data["checks"]}
    if params == "skewed_arm.toml":  # rod inertias m l^2/12: not affine in the parameters
        assert variants == {"baked"} and "not affine" in data["skipped"][0]
    else:
        assert variants == {"baked", "parametric"} and data["skipped"] == []


def test_verify_on_a_continuous_joint(tmp_path, capsys):
    from test_bad_input import XACRO, write_model
    from test_urdf_facts import _theta2

    params = write_model(tmp_path, _theta2(XACRO.read_text(), '<joint name="theta2" type="continuous">', ""))
    code, out, _ = run_cli(["verify", "--samples", "10", "--json", "--params", str(params)], capsys)
    assert code == 0 and json.loads(out)["passed"]


def test_a_failing_check_is_reported_and_exits_1(monkeypatch, capsys):
    """Against a reference that is not the model (its m2 changed), the Pinocchio comparisons of
    the mass-dependent terms fail and the kinematic ones still pass."""
    description = load_description()
    wrong = load_description(None, {"m2": 0.31})
    reference = verify_module._Reference(wrong)
    states = verify_module.random_states(description, 5, 0)
    compiled = oscarm_compiled(description)
    checks = {c.function: c for c in verify_module._check_variant(compiled, "baked", reference, states)
              if c.check.startswith("against Pinocchio")}
    assert not checks["M"].passed and not checks["nle"].passed and checks["M"].max_rel_error > 1e-4
    assert checks["J"].passed and checks["tip"].passed
    monkeypatch.setattr(verify_module, "PINOCCHIO_RTOL", 0.0)  # rounding alone now fails a check
    code, out, _ = run_cli(["verify", "--samples", "3"], capsys)
    assert code == 1 and "NO" in out and "checks passed" in out


def oscarm_compiled(description):
    from oscarm.generation import generate
    from oscarm.runtime import load

    return load(generate(description))


@pytest.mark.parametrize("args, fragment", [
    (["--samples", "0"], "--samples must be between 1 and 1,000,000"),
    (["--samples", "x"], "--samples expects an integer"),
    (["--seed", "-1"], "--seed must be >= 0"),
])
def test_verify_bad_input(args, fragment, capsys):
    assert_one_line_error(*run_cli(["verify", *args], capsys), fragment)


def test_the_energy_balance_would_catch_a_wrong_model():
    """Integrate the plant with a controller model off by 10 % in m2 driving it: energy is no
    longer conserved (the check is not vacuous); the exact model conserves it."""
    description = load_description()
    compiled = oscarm_compiled(description)
    q0, v0 = np.array([-0.03, 0.6, 1.2]), np.array([0.1, -0.4, 0.5])
    assert verify_module.energy_balance(compiled, "baked", q0, v0).passed

    class Leaky:
        def __init__(self, model):
            self.model = model

        def __getattr__(self, name):
            return getattr(self.model, name)

        def aba(self, q, v, tau):  # a small spurious force: energy drifts
            return self.model.aba(q, v, tau + 1e-3 * v)

    assert not verify_module.energy_balance(Leaky(compiled), "baked", q0, v0).passed
