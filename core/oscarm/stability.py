"""Stability of the nominal outer loop per task axis: Routh (continuous) and Jury (sampled) (neutral).

Under exact CCTC every task axis is the double integrator e'' = -u, u the outer loop's command
(Eqs. 19 and 21). Routh's condition on s^3 + Kd s^2 + Kp s + Ki (Eq. 22) decides the
continuous-time loop, but a sampled controller holds u over each period T, and a design that
Eq. 22 passes can diverge (Kd = 2500 at T = 1 ms: spectral radius 1.5). This module decides
the loop that is simulated:

* **sampled CCTC** (:func:`cctc_sampled_matrix`): with u_k = Kp e_k + Kd e'_k + Ki eps_k held
  over [kT, (k + 1)T), exactly e_{k+1} = e_k + T e'_k - T^2/2 u_k, e'_{k+1} = e'_k - T u_k,
  and the kernel's integral eps_{k+1} = eps_k + T e_k. States (e, e', eps), or (e, e') when
  Ki = 0 (the integrator is then not fed back, and its pole at 1 is not the loop's). With the
  one-sample delay (``Experiment.delay``) the controller acts on the previous sample's
  measurement, so (e_{k-1}, e'_{k-1}) join the state. Exact for the linearised exact-CCTC loop;
  for the nonlinear one (and for ACCTC) the nominal prediction, O(T) away.
* **sampled Ziegler-Nichols** (:func:`zn_sampled_matrix`): Eq. 31's PID with the derivative on
  the measurement through the first-order filter as the kernel discretises it,
  yf_{k+1} = yf_k + (1 - exp(-T N / Td)) (H_k - yf_k); states (e, e', eps, d), d = Hd - yf.
* **continuous** mode: Routh on the characteristic polynomial (Eq. 22 for CCTC; the filtered
  fourth-order polynomial for Ziegler-Nichols, :func:`zn_continuous_matrix`), and RK4 at the
  experiment's dt on its poles: the continuous loop is simulated by RK4 steps of dt, which
  multiply a pole lambda's mode by R(lambda dt) each, so a pole beyond RK4's region diverges
  in the simulation although Routh passes (Kd = 5000 at dt = 1 ms: lambda dt = -5, past RK4's
  -2.785 on the real axis).

A sampled loop is stable iff its characteristic polynomial passes the strict Jury conditions
(:func:`jury_stable`), equivalent to a spectral radius below 1; a continuous one iff the first
column of its Routh array is positive (:func:`routh_hurwitz_stable`). The tests compare both
with the eigenvalues of the matrices and with simulated divergence.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from oscarm.errors import InvalidValue
from oscarm.experiment import Experiment, Gains, zn_settings


def _leading_positive(coefficients) -> tuple[np.ndarray, int]:
    """Polynomials (..., n + 1) as floats with a positive leading coefficient (the same roots), and n."""
    a = np.asarray(coefficients, dtype=float)
    return np.where(a[..., :1] < 0, -a, a), a.shape[-1] - 1


def routh_hurwitz_stable(coefficients) -> bool | np.ndarray:
    """Whether every root of a real polynomial has a negative real part (Routh's criterion, strict).

    Parameters
    ----------
    coefficients : array_like, shape (..., n + 1)
        Highest power first (numpy's order), the leading one non-zero; leading dimensions are a
        batch of polynomials.

    Returns
    -------
    bool or ndarray of bool, shape (...)
        True when the first column of the Routh array is non-zero and of one sign; a zero
        there (a root on the imaginary axis, or a pair symmetric about it) counts as unstable.
    """
    a, n = _leading_positive(coefficients)
    width = n // 2 + 1
    above = np.zeros((*a.shape[:-1], width))
    below = np.zeros_like(above)
    above[..., :a[..., 0::2].shape[-1]] = a[..., 0::2]
    below[..., :a[..., 1::2].shape[-1]] = a[..., 1::2]
    ok = np.asarray(above[..., 0] > 0)
    for _ in range(n):
        ok &= below[..., 0] > 0
        pivot = np.where(ok[..., None], below[..., :1], 1.0)
        nxt = np.zeros_like(below)
        nxt[..., :-1] = (below[..., :1] * above[..., 1:] - above[..., :1] * below[..., 1:]) / pivot
        above, below = below, nxt
    return bool(ok) if ok.ndim == 0 else ok


def jury_stable(coefficients) -> bool | np.ndarray:
    """Whether every root of a real polynomial lies strictly inside the unit circle (Jury's test).

    ``coefficients``, shape (..., n + 1), as :func:`routh_hurwitz_stable` takes them (a batch
    in the leading dimensions). Returns, per polynomial, whether the strict Jury conditions
    hold: P(1) > 0, (-1)^n P(-1) > 0, |a_0| < a_n, and in every further row of the Jury table
    the first entry larger in magnitude than the last.
    """
    a, n = _leading_positive(coefficients)
    powers = np.arange(n, -1, -1)
    ok = np.asarray((a.sum(axis=-1) > 0) & ((-1.0) ** n * (a * (-1.0) ** powers).sum(axis=-1) > 0))
    row = a[..., ::-1]  # a_0 .. a_n
    ok &= np.abs(row[..., 0]) < np.abs(row[..., -1])
    while row.shape[-1] > 3:
        # b_k = a_0 a_k - a_n a_{n-k}, k = 0 .. n-1: the table's next row, reversed so that its
        # first entry is the one compared with the last.
        size = row.shape[-1]
        k = np.arange(size - 1)
        row = row[..., :1] * row[..., k] - row[..., -1:] * row[..., size - 1 - k]
        ok &= np.abs(row[..., 0]) > np.abs(row[..., -1])
        row = row[..., ::-1]
    return bool(ok) if ok.ndim == 0 else ok


def characteristic_polynomial(A) -> np.ndarray:
    """det(z I - A)'s coefficients, highest power first, for a batch of square matrices.

    Faddeev-LeVerrier: exact in exact arithmetic and a few matrix products for the small loop
    matrices here (numpy's ``poly`` takes one matrix at a time).

    Parameters
    ----------
    A : array_like, shape (..., n, n)

    Returns
    -------
    ndarray, shape (..., n + 1)
    """
    A = np.asarray(A, dtype=float)
    n = A.shape[-1]
    c = np.zeros((*A.shape[:-2], n + 1))
    c[..., 0] = 1.0
    Mk = np.zeros_like(A)
    eye = np.eye(n)
    for k in range(1, n + 1):
        Mk = A @ Mk + c[..., k - 1, None, None] * eye
        c[..., k] = -np.trace(A @ Mk, axis1=-2, axis2=-1) / k
    return c


def cctc_sampled_matrix(Kp, Kd, Ki, T: float, delay: bool = False, integral: bool | None = None) -> np.ndarray:
    """The sampled CCTC loop of one axis, x_{k+1} = A x_k (see the module docstring).

    Parameters
    ----------
    Kp, Kd, Ki : float or array_like
        The axis's gains (1/s^2, 1/s, 1/s^3); arrays (broadcast together) give a batch.
    T : float
        The sampling period, s.
    delay : bool, default False
        The controller acts on the previous sample's measurement.
    integral : bool, optional
        Whether the integrator is fed back; default ``Ki != 0`` (which a batch must share).

    Returns
    -------
    ndarray, shape (..., k, k)
        k = 3 (e, e', eps), or 2 without the integrator (Ki = 0); 2 more with the delay
        (e_{k-1}, e'_{k-1}).
    """
    Kp, Kd, Ki = np.broadcast_arrays(*(np.asarray(x, dtype=float) for x in (Kp, Kd, Ki)))
    if integral is None:
        if np.any(Ki != 0) and np.any(Ki == 0):
            raise InvalidValue("a batch of sampled loops shares whether Ki = 0 (the integrator's state)")
        integral = bool(np.any(Ki != 0))
    n = 2 + integral
    size = n + 2 * delay
    measured = (n, n + 1) if delay else (0, 1)
    # u_k = (Kp, Kd) . (the measured e, e') + Ki eps_k, as a row over the state.
    u = np.zeros((*Kp.shape, size))
    u[..., measured[0]], u[..., measured[1]] = Kp, Kd
    if integral:
        u[..., 2] = Ki
    A = np.zeros((*Kp.shape, size, size))
    A[..., 0, 0], A[..., 0, 1] = 1.0, T
    A[..., 0, :] -= T * T / 2 * u
    A[..., 1, 1] = 1.0
    A[..., 1, :] -= T * u
    if integral:
        A[..., 2, 2] = 1.0
        A[..., 2, measured[0]] += T  # eps integrates the controller's (measured) error
    if delay:
        A[..., n, 0] = A[..., n + 1, 1] = 1.0
    return A


def _zn_parts(ku: float, tu: float, N: float):
    kc, Ti, Td = zn_settings(ku, tu)
    return kc, Ti, Td, N / Td


def zn_sampled_matrix(ku: float, tu: float, N: float, T: float, delay: bool = False) -> np.ndarray:
    """The sampled Ziegler-Nichols loop of one axis (Eq. 31 with the kernel's filter), x_{k+1} = A x_k.

    u_k = kc ((1 + N) e_k + eps_k / Ti - N d_k), d = Hd - yf the filter's state as an error
    (for a constant reference), d_{k+1} = d_k + beta (e_k - d_k) with beta = 1 - exp(-T N / Td).

    Parameters
    ----------
    ku, tu, N : float
        Ultimate gain (1/s^2), ultimate period (s) and derivative filter divisor.
    T : float
        The sampling period, s.
    delay : bool, default False
        The controller (and the filter) act on the previous sample's measurement.

    Returns
    -------
    ndarray, shape (4, 4) or (6, 6)
        States (e, e', eps, d), and (e_{k-1}, e'_{k-1}) with the delay.
    """
    kc, Ti, _, rate = _zn_parts(ku, tu, N)
    beta = 1.0 - np.exp(-T * rate)
    size = 4 + 2 * delay
    A = np.zeros((size, size))
    measured = 4 if delay else 0
    u = np.zeros(size)
    u[measured] += kc * (1.0 + N)
    u[2] += kc / Ti
    u[3] += -kc * N
    A[0, 0], A[0, 1] = 1.0, T
    A[0] -= T * T / 2 * u
    A[1, 1] = 1.0
    A[1] -= T * u
    A[2, 2] = 1.0
    A[2, measured] += T
    A[3, 3] = 1.0 - beta
    A[3, measured] += beta
    if delay:
        A[4, 0] = A[5, 1] = 1.0
    return A


def zn_continuous_matrix(ku: float, tu: float, N: float) -> np.ndarray:
    """The continuous Ziegler-Nichols loop of one axis, x' = A x, states (e, e', eps, d).

    e'' = -kc ((1 + N) e + eps / Ti - N d), eps' = e, d' = (N / Td)(e - d): the fourth-order
    polynomial whose Routh test decides it.
    """
    kc, Ti, _, rate = _zn_parts(ku, tu, N)
    return np.array([[0.0, 1.0, 0.0, 0.0],
                     [-kc * (1.0 + N), 0.0, -kc / Ti, kc * N],
                     [1.0, 0.0, 0.0, 0.0],
                     [rate, 0.0, 0.0, -rate]])


def cctc_continuous_polynomial(Kp, Kd, Ki) -> np.ndarray:
    """Eq. 21's characteristic polynomial s^3 + Kd s^2 + Kp s + Ki, shape (..., 4), or (..., 3)
    for s^2 + Kd s + Kp when every Ki is 0 (the integrator is then not fed back)."""
    Kp, Kd, Ki = np.broadcast_arrays(*(np.asarray(x, dtype=float) for x in (Kp, Kd, Ki)))
    columns = [np.ones_like(Kp), Kd, Kp] + ([Ki] if np.any(Ki != 0) else [])
    return np.stack(columns, axis=-1)


@dataclass(frozen=True)
class LoopStability:
    """The nominal loop's stability per design and task axis (:func:`loop_stability`).

    Attributes
    ----------
    stable : ndarray of bool, shape (n, m)
        Jury (sampled), or Routh and RK4 at dt (continuous), passed.
    radius : ndarray, shape (n, m)
        The spectral radius of the sampled loop's matrix (stable iff < 1), or, in continuous
        mode, the largest real part of its poles, 1/s (stable iff < 0).
    test : str
        ``"jury"`` or ``"routh"``.
    rk4_growth : ndarray, shape (n, m), optional
        Continuous mode: the largest |R(lambda dt)| over the poles, what one RK4 step multiplies
        the loop's fastest-growing mode by (stable iff < 1 as well as Routh); None when sampled.
    """

    stable: np.ndarray
    radius: np.ndarray
    test: str
    rk4_growth: np.ndarray | None = None

    @property
    def designs_stable(self) -> np.ndarray:
        """Shape (n,): every axis of the design stable."""
        return self.stable.all(axis=1)

    def first_unstable(self) -> tuple[int, int] | None:
        """(design, axis) of the first unstable one, or None."""
        bad = np.argwhere(~self.stable)
        return (int(bad[0][0]), int(bad[0][1])) if bad.size else None


def loop_stability(experiment: Experiment, gains: Gains | None, m: int) -> LoopStability:
    """Decide the nominal outer loop of each design and task axis (the module docstring).

    Parameters
    ----------
    experiment : Experiment
        Its controller, mode, T and delay (ZN: its ``zn_ku``, ``zn_tu``, ``zn_N``).
    gains : Gains or None
        The CCTC designs (ignored by ZN, which is one design; None: ``Gains.default(m)``).
    m : int
        Task axes.

    Returns
    -------
    LoopStability
    """
    sampled = experiment.mode == "sampled"
    test = "jury" if sampled else "routh"
    if experiment.controller == "zn":
        ku, tu, N = experiment.zn_ku, experiment.zn_tu, experiment.zn_N
        A = zn_sampled_matrix(ku, tu, N, experiment.T, experiment.delay) if sampled else zn_continuous_matrix(ku, tu, N)
        stable, radius = _decide(A[None], sampled)
        n = 1 if gains is None else gains.n
        if sampled:
            return LoopStability(np.full((n, m), stable[0]), np.full((n, m), radius[0]), test)
        growth = rk4_growth(np.linalg.eigvals(A)[None], experiment.dt)
        return LoopStability(np.full((n, m), stable[0] & (growth[0] < 1.0)), np.full((n, m), radius[0]), test,
                             np.full((n, m), growth[0]))
    gains = gains if gains is not None else Gains.default(m)
    Kp, Kd, Ki = gains.Kp.ravel(), gains.Kd.ravel(), gains.Ki.ravel()
    stable = np.zeros(Kp.size, dtype=bool)
    radius = np.zeros(Kp.size)
    growth = None if sampled else np.zeros(Kp.size)
    for rows in (np.flatnonzero(Ki == 0), np.flatnonzero(Ki != 0)):  # the integrator's state, or none
        if rows.size == 0:
            continue
        if sampled:
            A = cctc_sampled_matrix(Kp[rows], Kd[rows], Ki[rows], experiment.T, experiment.delay, bool(Ki[rows[0]] != 0))
            stable[rows], radius[rows] = _decide(A, True)
        else:
            poly = cctc_continuous_polynomial(Kp[rows], Kd[rows], Ki[rows])
            stable[rows] = routh_hurwitz_stable(poly)
            # The poles of s^3 + Kd s^2 + Kp s + Ki (s^2 + ...): a companion matrix's eigenvalues.
            companion = np.zeros((rows.size, poly.shape[1] - 1, poly.shape[1] - 1))
            companion[:, 0, :] = -poly[:, 1:]
            companion[:, np.arange(1, poly.shape[1] - 1), np.arange(poly.shape[1] - 2)] = 1.0
            poles = np.linalg.eigvals(companion)
            radius[rows] = poles.real.max(axis=-1)
            growth[rows] = rk4_growth(poles, experiment.dt)
            stable[rows] &= growth[rows] < 1.0
    shape = gains.Kp.shape
    return LoopStability(stable.reshape(shape), radius.reshape(shape), test,
                         None if growth is None else growth.reshape(shape))


def check_stability(stability: LoopStability, experiment: Experiment, task_axes) -> None:
    """Refuse, in one line, the first design whose loop :func:`loop_stability` finds unstable.

    Raises
    ------
    InvalidValue
        Naming the design, the axis and the spectral radius (the largest pole's real part in
        continuous mode), and how to run it anyway.
    """
    bad = stability.first_unstable()
    if bad is None:
        return
    i, a = bad
    r = stability.radius[i, a]
    who = ("the Ziegler-Nichols design" if experiment.controller == "zn" else f"design {i}") + f" axis {task_axes[a]}"
    if stability.test == "jury":
        what = (f"the loop sampled at T = {experiment.T * 1e3:g} ms{' with the one-sample delay' if experiment.delay else ''} "
                f"is unstable (Jury): spectral radius {r:.6g} >= 1; lower the gains or T")
    elif r >= 0:
        what = f"the continuous loop is unstable (Routh): a pole at real part {r:.6g} 1/s >= 0; lower the gains"
    else:
        what = (f"the continuous loop's fastest pole is beyond RK4's step at dt = {experiment.dt * 1e3:g} ms: one step "
                f"multiplies its mode by {stability.rk4_growth[i, a]:.6g} >= 1 (Routh passes); lower the gains or dt")
    raise InvalidValue(f"{who}: {what} (simulate runs it with --allow-unstable, the API with allow_unstable=True)")


def _decide(A: np.ndarray, sampled: bool) -> tuple[np.ndarray, np.ndarray]:
    """Per matrix of a batch (..., k, k): the test's verdict on its characteristic polynomial,
    and its spectral radius (sampled) or largest pole real part (continuous).

    In floating point the polynomial's coefficients of a loop whose poles crowd z = 1 (a small
    T^3 Ki: P(1) = T^3 Ki lies below the coefficients' rounding) cannot be told from an
    unstable one's; where the floating-point verdict disagrees with the eigenvalues', Jury's
    test is run again in exact rational arithmetic on the same matrix, whose verdict stands."""
    with np.errstate(all="ignore"):  # a diverging batch's Jury table may overflow: unstable anyway
        poly = characteristic_polynomial(A)
        poles = np.linalg.eigvals(A)
        if not sampled:
            return routh_hurwitz_stable(poly), poles.real.max(axis=-1)
        stable, radius = np.asarray(jury_stable(poly)), np.abs(poles).max(axis=-1)
    flat, matrices = stable.reshape(-1), A.reshape(-1, *A.shape[-2:])
    for i in np.flatnonzero(flat != (radius.reshape(-1) < 1)):
        flat[i] = _jury_exact(matrices[i])
    return flat.reshape(stable.shape), radius


def _jury_exact(A: np.ndarray) -> bool:
    """Jury's strict conditions on det(zI - A), in exact rational arithmetic on A's float entries."""
    from fractions import Fraction

    n = A.shape[0]
    a = [[Fraction(float(x)) for x in row] for row in A]
    eye = [[Fraction(int(i == j)) for j in range(n)] for i in range(n)]

    def mul(X, Y):
        return [[sum(X[i][k] * Y[k][j] for k in range(n)) for j in range(n)] for i in range(n)]

    c, M = [Fraction(1)], [[Fraction(0)] * n for _ in range(n)]
    for k in range(1, n + 1):  # Faddeev-LeVerrier, as characteristic_polynomial
        M = [[x + c[-1] * e for x, e in zip(r, er)] for r, er in zip(mul(a, M), eye)]
        AM = mul(a, M)
        c.append(-sum(AM[i][i] for i in range(n)) / k)
    if not (sum(c) > 0 and (-1) ** n * sum(x * (-1) ** (n - i) for i, x in enumerate(c)) > 0):
        return False
    row = c[::-1]
    if not abs(row[0]) < abs(row[-1]):
        return False
    while len(row) > 3:
        size = len(row)
        row = [row[0] * row[k] - row[-1] * row[size - 1 - k] for k in range(size - 1)]
        if not abs(row[0]) > abs(row[-1]):
            return False
        row = row[::-1]
    return True




#: RK4's stability function R(z) = 1 + z + z^2/2 + z^3/6 + z^4/24: an explicit step of h
#: multiplies a mode e^(lambda t) by R(lambda h).
_RK4 = np.array([1 / 24, 1 / 6, 1 / 2, 1.0, 1.0])


def rk4_growth(poles, dt: float) -> np.ndarray:
    """The largest |R(lambda dt)| over the last axis of ``poles`` (1/s): what one RK4 step of
    ``dt`` (s) multiplies the fastest-growing of those modes by; < 1 is stable."""
    return np.abs(np.polyval(_RK4, np.asarray(poles) * dt)).max(axis=-1)


def _plant_modes(M, K, D) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues and eigenvectors of the plant's state matrix [[0, I], [-M^-1 K, -M^-1 D]]."""
    M, K, D = (np.asarray(x, dtype=float) for x in (M, K, D))
    n = M.shape[0]
    A = np.block([[np.zeros((n, n)), np.eye(n)], [-np.linalg.solve(M, K), -np.linalg.solve(M, D)]])
    return np.linalg.eig(A)


def _rk4_ray_bound(z: complex) -> float:
    """The largest h with |R(z h)| <= 1, by bisection on the ray (RK4's region meets each ray of
    the left half-plane in one segment from 0)."""
    lo, hi = 0.0, 4.0 / abs(z)  # RK4's region lies within |z h| < 3
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if abs(np.polyval(_RK4, z * mid)) <= 1.0 + 1e-12 else (lo, mid)
    return lo


def rk4_limiting_mode(M, K, D) -> tuple[int, complex] | None:
    """The plant mode that sets :func:`rk4_stable_dt`'s bound: the coordinate (index into q) that
    moves most in it (its eigenvector's largest velocity component), the joint whose spring or
    damper to soften, and its eigenvalue (1/s; oscillatory, |Im| > |Re|, where a spring sets it,
    real where a damper does); None where no mode is faster than zero."""
    lam, vectors = _plant_modes(M, K, D)
    keep = np.flatnonzero(np.abs(lam) > 1e-9 * max(1.0, float(np.abs(lam).max())))
    if keep.size == 0:
        return None
    fastest = keep[int(np.argmin([_rk4_ray_bound(lam[i]) for i in keep]))]
    n = len(lam) // 2
    return int(np.argmax(np.abs(vectors[n:, fastest]))), complex(lam[fastest])


def rk4_stable_dt(M, K, D) -> float:
    """The largest RK4 step for which the free linear plant M q'' + D q' + K q = 0 is stable.

    A closed loop cannot be more stable than its integrator: a spring or damper that makes a
    mode fast (a URDF's joint damping on a light wrist link: 2 N m s/rad on 1.4e-4 kg m^2 is
    14,000 1/s) makes RK4 diverge at any dt above this unless the controller cancels the mode
    in every RK4 stage (``cancel_damper`` in continuous mode); an effort held over a sample
    cancels it as it was at the sample, which holds it on some plants and not on others.

    Every eigenvalue lambda of the plant's state matrix [[0, I], [-M^-1 K, -M^-1 D]] needs
    |R(lambda h)| <= 1; the largest such h per eigenvalue by bisection on the ray (RK4's region
    meets each ray of the left half-plane in one segment from 0), the least over the eigenvalues.

    Parameters
    ----------
    M : ndarray, shape (nq, nq)
        Joint-space inertia at the pose (kg, kg m^2).
    K, D : ndarray, shape (nq, nq)
        Stiffness (N/m, N m/rad) and damping (N s/m, N m s/rad).

    Returns
    -------
    float
        Seconds; inf where no mode is faster than zero (no springs or dampers).
    """
    lam, _ = _plant_modes(M, K, D)
    lam = lam[np.abs(lam) > 1e-9 * max(1.0, float(np.abs(lam).max()))]
    return float(min((_rk4_ray_bound(z) for z in lam), default=np.inf))


__all__ = ["LoopStability", "cctc_continuous_polynomial", "cctc_sampled_matrix", "characteristic_polynomial",
           "check_stability", "jury_stable", "loop_stability", "rk4_growth", "rk4_limiting_mode", "rk4_stable_dt",
           "routh_hurwitz_stable",
           "zn_continuous_matrix", "zn_sampled_matrix"]
