"""Structural properties of the derived dynamics, against finite differences and identities."""

from __future__ import annotations

import json

import casadi as ca
import numpy as np
import pytest
from conftest import assert_close
from scipy.integrate import solve_ivp


def test_J_is_the_derivative_of_tip(case):
    """Central differences of tip(q), step 1e-6: truncation ~1e-12, rounding ~1e-10."""
    c, h = case.compiled, 1e-6
    for q in case.q[:50]:
        J_fd = np.column_stack([(c.tip(q + h * e) - c.tip(q - h * e)) / (2 * h) for e in np.eye(case.nq)])
        np.testing.assert_allclose(c.J(q), J_fd, rtol=0, atol=1e-8)


def test_Jdot_is_the_time_derivative_of_J_along_a_trajectory(case):
    """Jdot(q, v) = d/dt J(q(t)) with q(t) = q + t v + t^2 a / 2, central difference in t."""
    c, h = case.compiled, 1e-5
    for q, v, a in zip(case.q[:50], case.v[:50], case.a[:50]):
        def path(t):
            return q + t * v + 0.5 * t * t * a
        dJ_fd = (c.J(path(h)) - c.J(path(-h))) / (2 * h)
        np.testing.assert_allclose(c.Jdot(q, v), dJ_fd, rtol=0, atol=1e-6 * max(1, np.abs(dJ_fd).max()))


def test_M_is_symmetric_positive_definite(case):
    M = case.compiled.M(case.q)
    np.testing.assert_array_equal(M, np.swapaxes(M, 1, 2))
    assert np.all(np.linalg.eigvalsh(M) > 0)


def test_M_is_the_derivative_of_rnea_in_a(case):
    """rnea is affine in a, so a unit step recovers M up to rounding."""
    c = case.compiled
    for q, v, a in zip(case.q[:30], case.v[:30], case.a[:30]):
        base = c.rnea(q, v, a)
        M_fd = np.column_stack([c.rnea(q, v, a + e) - base for e in np.eye(case.nq)])
        np.testing.assert_allclose(c.M(q), M_fd, rtol=0, atol=1e-12 * max(1, np.abs(M_fd).max()))


def test_nle_is_C_v_plus_g(case):
    c = case.compiled
    nle = c.nle(case.q, case.v)
    Cv = np.einsum("nij,nj->ni", c.C(case.q, case.v), case.v)
    assert_close(nle, Cv + c.g(case.q), 1e-12, "nle = C v + g")


def test_Mdot_minus_2C_is_skew_and_Mdot_is_C_plus_CT(case):
    """Mdot = dM/dq . v exactly (casadi jtimes on the same Functions in the virtual machine)."""
    functions = json.loads((case.compiled.folder / "functions.json").read_text())
    M_fn = ca.Function.deserialize(functions["M"])
    q = ca.SX.sym("q", case.nq)
    v = ca.SX.sym("v", case.nq)
    Mdot_fn = ca.Function("Mdot", [q, v], [ca.jtimes(M_fn(q), q, v)])
    C = case.compiled.C(case.q, case.v)
    for i in range(len(case.q)):
        Mdot = np.array(Mdot_fn(case.q[i], case.v[i]))
        N = Mdot - 2 * C[i]
        scale = max(1, np.abs(Mdot).max())
        np.testing.assert_allclose(N + N.T, 0, atol=1e-12 * scale)
        np.testing.assert_allclose(Mdot, C[i] + C[i].T, rtol=0, atol=1e-12 * scale)


def test_aba_inverts_rnea(case):
    c = case.compiled
    tau = c.rnea(case.q, case.v, case.a)
    assert_close(c.aba(case.q, case.v, tau), case.a, 1e-10, "aba(rnea(a)) = a")


@pytest.mark.slow
@pytest.mark.parametrize("name", ["default", "heavy"])
def test_unforced_undamped_plant_conserves_energy(name):
    """Cb = 0, tau = 0: M a + nle + K q = 0 conserves T + V (DOP853, rtol = atol = 1e-12)."""
    from conftest import PARAMETER_SETS

    import oscarm

    c = oscarm.compile_model(None, dict(PARAMETER_SETS[name], Cb=0.0))
    K = c.K()
    base = c.joint_names.index("x_b")
    q0 = np.array([np.pi / 4, np.pi / 2, 0.0])
    q0 = np.insert(np.delete(q0, 2), base, -0.03)
    v0 = np.insert(np.array([1.5, -2.0]), base, 0.5)
    aba = c.workspace("aba")

    def rhs(_, s):
        q, v = s[:3], s[3:]
        return np.concatenate([v, aba(q, v, -K @ q)[0]])

    sol = solve_ivp(rhs, (0.0, 5.0), np.concatenate([q0, v0]), method="DOP853", rtol=1e-12,
                    atol=1e-12, t_eval=np.linspace(0, 5, 1001))
    assert sol.success
    E = c.energy(sol.y[:3].T.copy(), sol.y[3:].T.copy())
    drift = np.max(np.abs(E["total"] - E["total"][0]))
    assert drift <= 1e-8 * E["kinetic"].max(), (drift, E["kinetic"].max())
