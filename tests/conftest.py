"""Shared fixtures: a private generated/ folder, the parameter sets and seeded random states."""

from __future__ import annotations

import os

import numpy as np
import pytest

#: The default model and two other parameter sets (the consistency tests run on all three).
PARAMETER_SETS = {
    "default": {},
    "heavy": {"a1": 0.4, "a2": 0.35, "m1": 1.2, "m2": 0.7, "Mb": 5.0, "Kb": 1500.0, "Cb": 0.0, "g": 9.81},
    "light": {"a1": 0.15, "a2": 0.3, "m1": 0.2, "m2": 0.9, "Mb": 0.8, "Kb": 200.0, "Cb": 10.0, "g": 1.62},
}
N_STATES = 100


@pytest.fixture(scope="session", autouse=True)
def generated_dir(tmp_path_factory):
    """Every test generates into its own session folder, never into the checkout's generated/."""
    root = tmp_path_factory.mktemp("generated")
    old = os.environ.get("OSCARM_GENERATED_DIR")
    os.environ["OSCARM_GENERATED_DIR"] = str(root)
    yield root
    if old is None:
        os.environ.pop("OSCARM_GENERATED_DIR", None)
    else:
        os.environ["OSCARM_GENERATED_DIR"] = old


def random_states(nq: int, base_index: int, n: int = N_STATES, seed: int = 20261213):
    """Seeded states: angles in +-pi, the base in +-0.1 m, velocities and accelerations in +-5."""
    rng = np.random.default_rng(seed)
    q = rng.uniform(-np.pi, np.pi, (n, nq))
    q[:, base_index] = rng.uniform(-0.1, 0.1, n)
    v = rng.uniform(-5.0, 5.0, (n, nq))
    a = rng.uniform(-5.0, 5.0, (n, nq))
    return q, v, a


def assert_close(actual, reference, tol: float, what: str = ""):
    """Assert ||actual - reference||_inf <= tol * max(1, ||reference||_inf), per state."""
    actual = np.asarray(actual, dtype=float)
    reference = np.asarray(reference, dtype=float)
    assert actual.shape == reference.shape, f"{what}: shape {actual.shape} != {reference.shape}"
    for i, (x, r) in enumerate(zip(actual.reshape(len(actual), -1), reference.reshape(len(reference), -1))):
        err = np.max(np.abs(x - r))
        bound = tol * max(1.0, np.max(np.abs(r)))
        assert err <= bound, f"{what} state {i}: error {err:.3e} > {bound:.3e}"


class Case:
    """One parameter set: its description, symbolic model, compiled variants and Pinocchio model."""

    def __init__(self, name: str, overrides: dict):
        import oscarm
        from oscarm.symbolic import derive
        from oscarm.urdf import load_description

        self.name = name
        self.description = load_description(None, overrides)
        self.symbolic = derive(self.description)
        self.compiled = oscarm.compile_model(None, overrides)
        self.pin_model = self.description.pinocchio_model()
        self.nq = self.description.nq
        self.base = self.description.joint_names.index(self.description.params.base_joint)
        self.q, self.v, self.a = random_states(self.nq, self.base)


_CASES: dict[str, Case] = {}


@pytest.fixture(scope="session", params=list(PARAMETER_SETS))
def case(request) -> Case:
    if request.param not in _CASES:
        _CASES[request.param] = Case(request.param, PARAMETER_SETS[request.param])
    return _CASES[request.param]


@pytest.fixture(scope="session")
def default_case() -> Case:
    if "default" not in _CASES:
        _CASES["default"] = Case("default", {})
    return _CASES["default"]
