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


def predict_families(table) -> dict[str, dict]:
    """GM(1,1) forecast of each gain family's next x_j (Section 3.1): ``oscarm gra --predict``.

    Each family's designs, in increasing gain, must be four or more at equally spaced gains; the
    forecast is at the next gain of that spacing.

    Parameters
    ----------
    table : GreyTable
        Graded families (:func:`oscarm.tuning.grey.grey_relational_grades`); a design's gain is
        its entry named after the family (``Kp`` for family ``Kp``), or its only entry.

    Returns
    -------
    dict of str to dict
        Per family: ``gain`` (the next gain, 1/s^2, 1/s or 1/s^3), ``x_j`` (the forecast RMS error,
        m) and ``fit_error`` (the mean relative residual of the fit on the family's points,
        k = 2..n, :meth:`GM11.relative_error`).

    Raises
    ------
    InvalidValue
        For a family of fewer than four designs, of gains not equally spaced, or with a diverged
        design (no x_j).
    """
    out = {}
    for family, designs in table.families.items():
        points = []
        for d in designs:
            gain = d.gains[family] if family in d.gains else (next(iter(d.gains.values())) if len(d.gains) == 1 else None)
            if gain is None:
                raise InvalidValue(f"family {family}: its designs name no {family} gain to forecast along")
            points.append((float(gain), d.x_j, d.diverged))
        points.sort()
        gains = np.array([g for g, _, _ in points])
        if len(points) < 4:
            raise InvalidValue(f"GM(1,1) forecasts a family of 4 or more equally spaced gains; {family} has "
                               f"{len(points)} ({', '.join(f'{g:g}' for g in gains)})")
        step = np.diff(gains)
        if step[0] <= 0 or not np.allclose(step, step[0], rtol=1e-9, atol=0):
            raise InvalidValue(f"GM(1,1) forecasts a family of equally spaced gains; {family}'s are "
                               f"{', '.join(f'{g:g}' for g in gains)}")
        if any(diverged or not np.isfinite(x) for _, x, diverged in points):
            raise InvalidValue(f"family {family} has a diverged design (no x_j): GM(1,1) needs every value")
        model = fit_gm11([x for _, x, _ in points])
        out[family] = {"gain": float(gains[-1] + step[0]), "x_j": float(model.predict(steps=1)[-1]),
                       "fit_error": model.relative_error()}
    return out
