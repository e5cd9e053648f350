"""GM(1,1) against series whose grey coefficients are known in closed form."""

from __future__ import annotations

import numpy as np
import pytest

from oscarm import OscarmError
from oscarm.tuning.gm11 import fit_gm11


@pytest.mark.parametrize("c, r", [(0.01, 0.8), (2.0, 1.1), (0.0043, 0.97)])
def test_geometric_series(c, r):
    """x0(k) = c r^(k-1) satisfies the grey equation exactly with a = 2(1-r)/(1+r), b = 2c/(1+r),
    and the model forecasts (e^a - 1) c r/(1-r) e^(-a k)."""
    x0 = c * r ** np.arange(8)
    model = fit_gm11(x0)
    assert model.a == pytest.approx(2 * (1 - r) / (1 + r), rel=1e-10)
    assert model.b == pytest.approx(2 * c / (1 + r), rel=1e-10)
    k = np.arange(1, 12)
    expected = (np.exp(model.a) - 1) * c * r / (1 - r) * np.exp(-model.a * k)
    np.testing.assert_allclose(model.predict(steps=4)[1:], expected, rtol=1e-10)


def test_exponential_trend_is_recovered():
    """For a slowly varying exponential, e^(-a) approaches the true ratio."""
    x0 = 5.0 * np.exp(-0.05 * np.arange(10))
    model = fit_gm11(x0)
    assert np.exp(-model.a) == pytest.approx(np.exp(-0.05), rel=1e-3)
    assert model.relative_error() < 1e-3


def test_constant_series_has_zero_development_coefficient():
    model = fit_gm11([3.0, 3.0, 3.0, 3.0, 3.0])
    assert abs(model.a) < 1e-12
    np.testing.assert_allclose(model.predict(steps=2), 3.0, rtol=1e-12)


@pytest.mark.parametrize("series", [[1.0, 2.0, 3.0], [1.0, -1.0, 2.0, 3.0], [1.0, np.nan, 2.0, 3.0]])
def test_bad_series(series):
    with pytest.raises(OscarmError):
        fit_gm11(series)


def _table(series: dict, gains: dict):
    from oscarm.tuning.grey import grey_relational_grades

    return grey_relational_grades(series, {f: [{f: g} for g in gains[f]] for f in series})


def test_a_family_forecast_is_the_closed_form_next_value():
    """Geometric families at equally spaced gains: the forecast at the next gain is the closed
    form of test_geometric_series at k = n, and the fit error that closed form's residual."""
    from oscarm.tuning.gm11 import predict_families

    c, r = 0.0076, 0.8
    gains = {"Kp": [40.0, 10.0, 30.0, 20.0], "Kd": [5.0, 10.0, 15.0, 20.0, 25.0]}  # Kp given out of order
    series = {"Kp": [c * r ** (g / 10 - 1) for g in gains["Kp"]], "Kd": list(0.0043 * 1.2 ** np.arange(5))}
    forecast = predict_families(_table(series, gains))
    a = 2 * (1 - r) / (1 + r)
    assert forecast["Kp"]["gain"] == 50.0 and forecast["Kd"]["gain"] == 30.0
    assert forecast["Kp"]["x_j"] == pytest.approx((np.exp(a) - 1) * c * r / (1 - r) * np.exp(-a * 4), rel=1e-10)
    k = np.arange(1, 4)
    fitted = (np.exp(a) - 1) * c * r / (1 - r) * np.exp(-a * k)  # the whitened equation's x0_hat(2..4)
    residual = np.mean(np.abs(fitted - c * r ** k) / (c * r ** k))
    assert forecast["Kp"]["fit_error"] == pytest.approx(residual, rel=1e-9) and 0 < residual < 0.01


@pytest.mark.parametrize("gains, fragment", [
    ({"Kp": [10.0, 20.0, 30.0]}, "4 or more equally spaced gains; Kp has 3 (10, 20, 30)"),
    ({"Kp": [10.0, 20.0, 35.0, 40.0]}, "equally spaced gains; Kp's are 10, 20, 35, 40"),
])
def test_a_family_gm11_cannot_forecast_is_one_line(gains, fragment):
    from oscarm.errors import InvalidValue
    from oscarm.tuning.gm11 import predict_families

    series = {"Kp": [0.007, 0.006, 0.005, 0.0045][:len(gains["Kp"])]}
    with pytest.raises(InvalidValue) as info:
        predict_families(_table(series, gains))
    assert fragment in str(info.value) and "\n" not in str(info.value)


def test_gra_predict_prints_the_forecast_of_the_papers_table_1(tmp_path, capsys):
    import json

    from test_bad_input import run_cli

    from oscarm.tuning.gm11 import predict_families
    from oscarm.tuning.sweeps import PAPER_X_J, read_measurements

    rows = ["family,gain,value,x_j"] + [f"{family},{family},{10 * (k + 1)},{x}" for family, xs in PAPER_X_J["x"].items()
                                        for k, x in enumerate(xs)]
    csv = tmp_path / "table1.csv"
    csv.write_text("\n".join(rows) + "\n")
    code, out, err = run_cli(["gra", str(csv), "--predict", "--json"], capsys)
    assert code == 0, err
    data = json.loads(out)
    values, gains = read_measurements(csv)
    from oscarm.tuning.grey import grey_relational_grades

    assert data["prediction"] == predict_families(grey_relational_grades(values, gains))
    assert set(data["prediction"]) == {"Kp", "Kd", "Ki"} and data["prediction"]["Kp"]["gain"] == 50.0
    assert data["prediction"]["Kd"]["x_j"] > PAPER_X_J["x"]["Kd"][-1]  # Kd's errors grow: so does the forecast
