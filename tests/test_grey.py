"""Grey relational analysis (Eqs. 25-29) against the paper's Tables 1 and 2."""

from __future__ import annotations

import math

import numpy as np
import pytest

from oscarm import OscarmError
from oscarm.tuning.grey import grey_relational_grades

# Tables 1 and 2 as printed: per family, rows of (x_j, x_i, Delta, gamma); then Gamma and rank.
TABLE_1 = {
    "Kp": [(0.00756, 0.56878, 0.56122, 1.00000), (0.00560, 0.76786, 0.76226, 0.84046),
           (0.00477, 0.90147, 0.89670, 0.75944), (0.00430, 1.00000, 0.99570, 0.70910)],
    "Kd": [(0.00430, 1.00000, 0.99570, 0.70910), (0.00536, 0.80224, 0.79688, 0.81799),
           (0.00638, 0.67398, 0.66760, 0.90872), (0.00730, 0.58904, 0.58174, 0.98099)],
    "Ki": [(0.00433, 1.00000, 0.99567, 0.70911), (0.00441, 0.98186, 0.97745, 0.71787),
           (0.00448, 0.96652, 0.96204, 0.72545), (0.00455, 0.95165, 0.94710, 0.73295)],
}
TABLE_1_GAMMA = {"Kp": 0.82725, "Kd": 0.85420, "Ki": 0.72134}
TABLE_1_RANK = {"Kp": 2, "Kd": 1, "Ki": 3}
TABLE_1_DELTA = (0.56122, 0.99570)

TABLE_2 = {
    "Kp": [(0.01707, 0.57030, 0.55323, 1.00000), (0.01265, 0.76939, 0.75674, 0.83743),
           (0.01079, 0.90214, 0.89135, 0.75613), (0.00973, 1.00000, 0.99027, 0.70578)],
    "Kd": [(0.00973, 1.00000, 0.99027, 0.70578), (0.01211, 0.80387, 0.79177, 0.81464),
           (0.01442, 0.67503, 0.66062, 0.90708), (0.01647, 0.59108, 0.57461, 0.98001)],
    "Ki": [(0.00982, 1.00000, 0.99018, 0.70582), (0.00999, 0.98260, 0.97261, 0.71427),
           (0.01016, 0.96665, 0.95649, 0.72220), (0.01032, 0.95165, 0.94133, 0.72982)],
}
TABLE_2_GAMMA = {"Kp": 0.82483, "Kd": 0.85188, "Ki": 0.71803}
TABLE_2_RANK = {"Kp": 2, "Kd": 1, "Ki": 3}
TABLE_2_DELTA = (0.55323, 0.99027)


def grade(table):
    return grey_relational_grades({f: [r[0] for r in rows] for f, rows in table.items()})


def test_table_1_to_the_last_printed_digit():
    result = grade(TABLE_1)
    for family, rows in TABLE_1.items():
        for design, (_, x_i, delta, gamma) in zip(result.families[family], rows):
            assert round(design.x_i, 5) == x_i
            assert round(design.delta, 5) == delta
            assert round(design.gamma, 5) == gamma
        assert round(result.Gamma[family], 5) == TABLE_1_GAMMA[family]
    assert result.rank == TABLE_1_RANK
    assert (round(result.delta_min, 5), round(result.delta_max, 5)) == TABLE_1_DELTA


def test_table_2_within_5e_4():
    result = grade(TABLE_2)
    for family, rows in TABLE_2.items():
        for design, (_, x_i, delta, gamma) in zip(result.families[family], rows):
            assert abs(design.x_i - x_i) <= 5e-4
            assert abs(design.delta - delta) <= 5e-4
            assert abs(design.gamma - gamma) <= 5e-4
        assert abs(result.Gamma[family] - TABLE_2_GAMMA[family]) <= 5e-4
    assert result.rank == TABLE_2_RANK


def test_table_2_x_i_come_from_unrounded_x_j():
    """From the rounded x_j, Table 2's x_i are off by up to ~3e-4; but every printed x_i lies in
    the interval that x_j within +-0.5e-5 of their printed values (rounding) allows."""
    worst = 0.0
    for rows in TABLE_2.values():
        x = np.array([r[0] for r in rows])
        lo, hi = x - 0.5e-5, x + 0.5e-5
        best = int(np.argmin(x))
        for k, (_, x_i, _, _) in enumerate(rows):
            worst = max(worst, abs(x.min() / x[k] - x_i))
            if k == best:
                assert x_i == 1.0
                continue
            interval = (lo[best] / hi[k], hi[best] / lo[k])
            assert interval[0] - 0.5e-5 <= x_i <= interval[1] + 0.5e-5, (k, x_i, interval)
    assert 1e-4 < worst < 5e-4


def test_deng_form_is_unit_free_and_the_paper_form_is_not():
    x = {f: [r[0] for r in rows] for f, rows in TABLE_1.items()}
    in_mm = {f: [1000 * v for v in vs] for f, vs in x.items()}
    deng_m, deng_mm = grey_relational_grades(x, form="deng"), grey_relational_grades(in_mm, form="deng")
    for f in x:
        assert deng_m.Gamma[f] == pytest.approx(deng_mm.Gamma[f], rel=1e-12)
    paper_m, paper_mm = grey_relational_grades(x), grey_relational_grades(in_mm)
    assert any(abs(paper_m.Gamma[f] - paper_mm.Gamma[f]) > 1e-3 for f in x)


def test_zeta_changes_resolution_not_the_reference_point():
    x = {f: [r[0] for r in rows] for f, rows in TABLE_1.items()}
    for zeta in (0.0, 0.25, 1.0):
        result = grey_relational_grades(x, zeta=zeta)
        # The design at Delta_min always has gamma = 1 (Eq. 28).
        assert max(d.gamma for ds in result.families.values() for d in ds) == pytest.approx(1.0)


def test_diverged_design_is_flagged_and_left_out():
    x = {"Kp": [0.0075, 0.0056, float("nan"), 0.0043], "Kd": [0.0043, 0.0053]}
    result = grey_relational_grades(x)
    bad = result.families["Kp"][2]
    assert bad.diverged and bad.x_i == 0.0 and math.isnan(bad.gamma)
    finite = [d.delta for ds in result.families.values() for d in ds if not d.diverged]
    assert result.delta_min == min(finite) and result.delta_max == max(finite)
    assert result.Gamma["Kp"] == pytest.approx(np.mean([d.gamma for d in result.families["Kp"] if not d.diverged]))
    assert result.as_dict()["families"]["Kp"][2]["gamma"] is None


@pytest.mark.parametrize("families, kwargs, message", [
    ({"Kp": [0.01]}, {}, "at least 2"),
    ({"Kp": [0.01, 0.02]}, {"zeta": 1.5}, "zeta must be in"),
    ({"Kp": [0.01, 0.02]}, {"zeta": -0.1}, "zeta must be in"),
    ({"Kp": [0.0, 0.02]}, {}, "x_j must be > 0"),
    ({"Kp": [-0.01, 0.02]}, {}, "x_j must be > 0"),
    ({"Kp": [0.01, 0.02]}, {"form": "other"}, "unknown form"),
])
def test_bad_input(families, kwargs, message):
    with pytest.raises(OscarmError, match=message):
        grey_relational_grades(families, **kwargs)


# Several responses (form "range"), worked by hand: two families of two designs, responses
# (rms, settling_time). rms spans [1, 3], settling [2, 4]; x* = (max - x) / span, Delta = 1 - x*,
# Delta_min = 0, Delta_max = 1, gamma = 0.5 / (Delta + 0.5) (zeta = 0.5).
#   A1 (1, 4): Delta (0, 1)   gamma (1, 1/3)   g = 2/3
#   A2 (2, 2): Delta (.5, 0)  gamma (1/2, 1)   g = 3/4
#   B1 (3, 4): Delta (1, 1)   gamma (1/3, 1/3) g = 1/3
#   B2 (1, 2): Delta (0, 0)   gamma (1, 1)     g = 1
WORKED = {"A": [{"rms": 1.0, "settling_time": 4.0}, {"rms": 2.0, "settling_time": 2.0}],
          "B": [{"rms": 3.0, "settling_time": 4.0}, {"rms": 1.0, "settling_time": 2.0}]}


def test_range_form_by_hand():
    from oscarm.tuning.grey import multi_response_grades

    table = multi_response_grades(WORKED, ("rms", "settling_time"))
    grades = {f: [d.grade for d in ds] for f, ds in table.families.items()}
    np.testing.assert_allclose(grades["A"], [2 / 3, 3 / 4], rtol=1e-15)
    np.testing.assert_allclose(grades["B"], [1 / 3, 1.0], rtol=1e-15)
    assert table.Gamma["A"] == pytest.approx(17 / 24, rel=1e-15) and table.Gamma["B"] == pytest.approx(2 / 3, rel=1e-15)
    assert table.rank == {"A": 1, "B": 2} and (table.delta_min, table.delta_max) == (0.0, 1.0)
    assert table.weights == (0.5, 0.5) and table.form == "range"
    assert table.best().grade == 1.0 and table.best().family == "B"
    np.testing.assert_allclose([table.families["A"][0].responses[r]["gamma"] for r in ("rms", "settling_time")],
                               [1.0, 1 / 3], rtol=1e-15)
    # Weights 3 : 1 (normalised to 0.75, 0.25): A = (0.75 + 0.25/3, 0.375 + 0.25), B = (1/3, 1).
    weighted = multi_response_grades(WORKED, ("rms", "settling_time"), (3.0, 1.0))
    np.testing.assert_allclose([d.grade for d in weighted.families["A"]], [0.75 + 0.25 / 3, 0.625], rtol=1e-15)
    assert weighted.Gamma["A"] == pytest.approx((0.75 + 0.25 / 3 + 0.625) / 2, rel=1e-15)


def test_range_form_equal_designs_and_diverged_ones():
    from oscarm.tuning.grey import multi_response_grades

    same = multi_response_grades({"A": [{"rms": 1.0}, {"rms": 1.0}], "B": [{"rms": 1.0}, {"rms": 1.0}]}, ("rms",))
    assert all(d.grade == 1.0 for ds in same.families.values() for d in ds) and same.delta_max == 0.0
    # A diverged design (NaN) takes no part in the ranges and has no grade.
    bad = {"A": [*WORKED["A"], {"rms": float("nan"), "settling_time": 1.0}], "B": WORKED["B"]}
    table = multi_response_grades(bad, ("rms", "settling_time"))
    assert table.families["A"][2].diverged and math.isnan(table.families["A"][2].grade)
    assert table.Gamma == multi_response_grades(WORKED, ("rms", "settling_time")).Gamma


@pytest.mark.parametrize("args, message", [
    ((("rms", "speed"),), "response"),
    ((("rms", "rms"),), "named twice"),
    ((("rms", "settling_time"), (1.0,)), "1 weights for 2 responses"),
    ((("rms", "settling_time"), (1.0, -1.0)), ">= 0 and not all 0"),
    ((("rms", "settling_time"), (0.0, 0.0)), ">= 0 and not all 0"),
])
def test_range_form_bad_input(args, message):
    from oscarm.tuning.grey import multi_response_grades

    with pytest.raises(OscarmError, match=message):
        multi_response_grades(WORKED, *args)


def test_several_responses_refuse_the_one_response_forms():
    from oscarm.tuning.sweeps import grading

    with pytest.raises(OscarmError, match="form 'paper' grades one response"):
        grading(("rms", "overshoot"), None, "paper")
    assert grading(("rms", "overshoot"), None, None)[2] == "range"
    assert grading(None, None, None) == (("rms",), (1.0,), "paper")


def test_one_response_other_than_the_rms_is_graded_in_the_range_form_and_zeta_0_refused():
    from oscarm.tuning.grey import multi_response_grades
    from oscarm.tuning.sweeps import grading

    assert grading(("settling_time",), None, None)[2] == "range"
    with pytest.raises(OscarmError, match="form 'paper' grades the RMS"):
        grading(("settling_time",), None, "paper")
    with pytest.raises(OscarmError, match="zeta must be > 0 in the range form"):
        multi_response_grades(WORKED, ("rms",), zeta=0.0)
