"""GM(1,1), the grey prediction model of the paper's Section 3.1, as a trend predictor.

For a positive series x0(1..n) (for example a gain family's RMS errors), GM(1,1) accumulates it,
x1(k) = sum_{i<=k} x0(i), fits the grey differential equation x0(k) + a z1(k) = b with the
background value z1(k) = (x1(k) + x1(k-1)) / 2 by least squares over k = 2..n, and predicts
x1 from the whitened equation dx1/dt + a x1 = b:

    x1_hat(k + 1) = (x0(1) - b/a) exp(-a k) + b/a,    x0_hat(k + 1) = x1_hat(k + 1) - x1_hat(k).

``a`` is the development coefficient (a < 0: growing series), ``b`` the grey input.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from oscarm.errors import InvalidValue


@dataclass(frozen=True)
class GM11:
    """A fitted GM(1,1) model.

    Attributes
    ----------
    a, b : float
        Development coefficient and grey input.
    x0 : ndarray, shape (n,)
        The series it was fitted to.
    """

    a: float
    b: float
    x0: np.ndarray

    def predict(self, steps: int = 0) -> np.ndarray:
        """x0_hat(1..n + steps): the fitted series followed by ``steps`` forecasts."""
        n = len(self.x0) + steps
        k = np.arange(n)
        if abs(self.a) < 1e-12:  # the limit a -> 0: x1 grows linearly with slope b
            x1 = self.x0[0] + self.b * k
        else:
            x1 = (self.x0[0] - self.b / self.a) * np.exp(-self.a * k) + self.b / self.a
        return np.concatenate([[self.x0[0]], np.diff(x1)])

    def relative_error(self) -> float:
        """Mean |x0_hat - x0| / x0 over k = 2..n (the usual residual check)."""
        fit = self.predict()
        return float(np.mean(np.abs(fit[1:] - self.x0[1:]) / self.x0[1:]))


def fit_gm11(x0) -> GM11:
    """Fit GM(1,1) to a positive series of at least four values.

    Raises
    ------
    OscarmError
        For fewer than four values, or non-positive or non-finite values.
    """
    x0 = np.asarray(x0, dtype=float)
    if x0.ndim != 1 or x0.size < 4:
        raise InvalidValue("GM(1,1) needs a series of at least 4 values")
    if not np.all(np.isfinite(x0)) or np.any(x0 <= 0):
        raise InvalidValue("GM(1,1) needs positive, finite values")
    x1 = np.cumsum(x0)
    z1 = 0.5 * (x1[1:] + x1[:-1])
    B = np.column_stack([-z1, np.ones_like(z1)])
    (a, b), *_ = np.linalg.lstsq(B, x0[1:], rcond=None)
    return GM11(float(a), float(b), x0)
