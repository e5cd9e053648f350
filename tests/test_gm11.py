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
