"""Property tests (hypothesis) over parameters, states, gains, GRA tables and raw input.

Each property is checked against a reference independent of the code under test: the paper's
closed-form terms typed in from Section 2.1 (tests/paper_model.py), rigid-body identities, the
roots of Eq. 21's characteristic polynomial, a direct reading of Eqs. 25-29 written here, and
for raw input the contract itself (a valid object or one of oscarm's one-line errors, never
another exception). Hypothesis runs derandomized (a fixed seed, no example database), so every
run draws the same 2,000 examples.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from paper_model import paper_dynamics

from oscarm.errors import OscarmError
from oscarm.experiment import Experiment, experiment_from_mapping, routh_stable
from oscarm.tuning.grey import grey_relational_grades
from oscarm.urdf import load_parameters

SETTINGS = dict(derandomize=True, database=None, deadline=None, suppress_health_check=[HealthCheck.too_slow])
#: Model order [x_b, theta1, theta2] from the paper's [theta1, theta2, x_b].
PAPER_TO_MODEL = [2, 0, 1]

angle = st.floats(-math.pi, math.pi)
rate = st.floats(-10.0, 10.0)


def _parameters():
    return st.fixed_dictionaries({
        "a1": st.floats(0.05, 1.0), "a2": st.floats(0.05, 1.0), "m1": st.floats(0.05, 5.0),
        "m2": st.floats(0.05, 5.0), "Mb": st.floats(0.1, 20.0), "Kb": st.floats(0.0, 5000.0),
        "Cb": st.floats(0.0, 50.0), "g": st.floats(0.0, 20.0), "x_b_range": st.floats(0.1, 1.0),
    })


@pytest.fixture(scope="module")
def parametric():
    import oscarm

    return oscarm.compile_model(parametric=True)


@pytest.fixture(scope="module")
def baked():
    import oscarm

    return oscarm.compile_model()


@settings(max_examples=300, **SETTINGS)
@given(p=_parameters(), x=st.tuples(angle, angle, st.floats(-0.3, 0.3)), xdot=st.tuples(rate, rate, rate))
def test_parametric_terms_equal_the_papers_closed_form(parametric, p, x, xdot):
    """M, C(x, xdot) + C_b xdot_b and K of Eq. 3 (corrected) from the compiled parametric
    variant at any parameter set: to 1e-12 relative."""
    vector = np.array([p[n] for n in parametric.parameter_names])
    q, v = np.array(x)[PAPER_TO_MODEL], np.array(xdot)[PAPER_TO_MODEL]
    M_ref, C_ref, K_ref = paper_dynamics(x, xdot, p, corrected=True)
    order = np.ix_(PAPER_TO_MODEL, PAPER_TO_MODEL)
    scale = max(1.0, np.abs(M_ref).max(), np.abs(C_ref).max(), p["Kb"])
    np.testing.assert_allclose(parametric.M(q, p=vector), M_ref[order], rtol=0, atol=1e-12 * scale)
    nle_plus_damping = parametric.nle(q, v, p=vector) + parametric.D(p=vector) @ v
    np.testing.assert_allclose(nle_plus_damping, C_ref[PAPER_TO_MODEL], rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(parametric.K(p=vector), K_ref[order], rtol=0, atol=1e-12 * scale)


@settings(max_examples=300, **SETTINGS)
@given(q=st.tuples(st.floats(-0.5, 0.5), angle, angle), v=st.tuples(rate, rate, rate),
       a=st.tuples(rate, rate, rate))
def test_the_inverse_and_forward_dynamics_invert_each_other(baked, q, v, a):
    """M symmetric positive definite; aba(q, v, rnea(q, v, a)) = a; rnea = M a + nle."""
    q, v, a = np.array(q), np.array(v), np.array(a)
    M = baked.M(q)
    np.testing.assert_array_equal(M, M.T)
    assert np.linalg.eigvalsh(M).min() > 0
    tau = baked.rnea(q, v, a)
    scale = max(1.0, np.abs(tau).max())
    np.testing.assert_allclose(tau, M @ a + baked.nle(q, v), rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(baked.aba(q, v, tau), a, rtol=0, atol=1e-9 * max(1.0, np.abs(a).max()))


gain = st.floats(1e-2, 1e3)


@settings(max_examples=400, **SETTINGS)
@given(kp=gain, kd=gain, ki=st.floats(1e-3, 1e5))
def test_routh_agrees_with_the_roots_of_eq_21(kp, kd, ki):
    """Eq. 22 holds exactly when every root of s^3 + kd s^2 + kp s + ki has a negative real
    part (away from the marginal boundary ki = kd kp, where rounding decides; ki = 0 puts a
    root at s = 0, which Eq. 22 accepts as the integrator switched off)."""
    if abs(ki - kd * kp) <= 1e-6 * kd * kp:
        return
    roots = np.roots([1.0, kd, kp, ki])
    assert bool(routh_stable(kp, kd, ki)) == bool(np.all(roots.real < 0))


def _direct_grey(families: dict[str, list[float]], zeta: float) -> dict[str, float]:
    """Eqs. 25-29 read directly: x_i = min x_j / x_j per family, Delta = |x_i - x_j| (Eq. 26 as
    printed), Delta_min/max over the table, gamma = (min + zeta max) / (Delta + zeta max)."""
    deltas = {f: [abs(min(x) / xj - xj) for xj in x] for f, x in families.items()}
    flat = [d for ds in deltas.values() for d in ds]
    lo, hi = min(flat), max(flat)
    return {f: sum((lo + zeta * hi) / (d + zeta * hi) for d in ds) / len(ds) for f, ds in deltas.items()}


@settings(max_examples=300, **SETTINGS)
@given(families=st.dictionaries(st.sampled_from(["Kp", "Kd", "Ki"]),
                                st.lists(st.floats(1e-4, 1.0), min_size=2, max_size=6), min_size=1),
       zeta=st.floats(0.01, 1.0))
def test_grey_grades_equal_a_direct_reading_of_eqs_25_to_29(families, zeta):
    expected = _direct_grey(families, zeta)
    if max(expected.values()) != max(expected.values()) or len({round(g, 12) for g in expected.values()}) < len(expected):
        return  # NaN or tied grades: the rank order is not defined by the grades alone
    table = grey_relational_grades(families, zeta=zeta)
    for family, grade in expected.items():
        assert table.Gamma[family] == pytest.approx(grade, rel=1e-12, abs=1e-15)
    order = sorted(expected, key=expected.get, reverse=True)
    assert [table.rank[f] for f in order] == list(range(1, len(order) + 1))


#: Raw values of every type TOML can hold (and a few Python can).
raw = st.one_of(st.none(), st.booleans(), st.integers(-10**20, 10**20), st.floats(allow_nan=True, allow_infinity=True),
                st.text(max_size=8), st.lists(st.floats(-10, 10), max_size=4),
                st.dictionaries(st.text(max_size=3), st.floats(-2, 2), max_size=2))
FIELDS = [f for f in Experiment.__dataclass_fields__] + ["horizn", "Kp"]


@settings(max_examples=350, **SETTINGS)
@given(mapping=st.dictionaries(st.sampled_from(FIELDS), raw, max_size=4))
def test_any_experiment_table_is_an_experiment_or_a_one_line_error(mapping):
    try:
        experiment = experiment_from_mapping(mapping, "fuzz.toml")
    except OscarmError as exc:
        assert len(str(exc).splitlines()) == 1
        return
    assert isinstance(experiment, Experiment)
    experiment.validate()  # what was accepted is valid


PSET = load_parameters()


@settings(max_examples=200, **SETTINGS)
@given(overrides=st.dictionaries(st.sampled_from([*PSET.names, "m3"]),
                                 st.one_of(raw, st.sampled_from(["0.5", " 2 ", "1e3", "-1", "nan", "inf", "0x10"])),
                                 max_size=3))
def test_any_parameter_override_is_applied_or_refused_in_one_line(overrides):
    try:
        pset = PSET.with_values(overrides)
    except OscarmError as exc:
        assert len(str(exc).splitlines()) == 1
        return
    for name, value in overrides.items():
        assert pset.parameters[name].value == float(value)
        assert math.isfinite(pset.parameters[name].value)


@settings(max_examples=150, **SETTINGS)
@given(rows=st.lists(st.tuples(st.sampled_from(["Kp", "Kd", "Ki", "Kx", ""]), st.sampled_from(["Kp", "Kd", "Ki", "k"]),
                               st.sampled_from(["10", "20", "30", "inf", "-1", "a", ""]),
                               st.sampled_from(["0.01", "0.02", "0", "-0.1", "nan", "x", ""])), max_size=6))
def test_any_measurements_file_is_graded_or_refused_in_one_line(tmp_path_factory, rows):
    from oscarm.tuning.sweeps import read_measurements

    path = tmp_path_factory.mktemp("csv") / "m.csv"
    path.write_text("family,gain,value,x_j\n" + "".join(",".join(r) + "\n" for r in rows))
    try:
        grey_relational_grades(*read_measurements(path))
    except OscarmError as exc:
        assert len(str(exc).splitlines()) == 1


def test_the_properties_draw_at_least_2000_examples():
    """Issue 11's floor, read off the settings above."""
    tests = [v for k, v in globals().items() if k.startswith("test_") and hasattr(v, "hypothesis")]
    total = sum(t._hypothesis_internal_use_settings.max_examples for t in tests)
    assert total >= 2000, total
