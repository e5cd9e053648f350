"""Our derived dynamics against the paper's printed closed-form terms (Section 2.1).

Findings, settled by checks independent of both (energy from the point-mass positions, the
polarisation of the kinetic energy, the energy balance of the unforced plant):

- M_r, M_br, M_b/r and C_r agree with Pinocchio to rounding.
- C_br: the velocity terms agree; the printed gravity term (m1 + m2) g x_b is wrong. With x_b
  measured from the unstretched spring the base row carries the constant weight
  (Mb + m1 + m2) g; measured from static equilibrium (Eq. 1) it carries none. A force
  proportional to x_b is a spring, not gravity.
- C_b/r: the printed -(m1 + m2) a1 xdot_b thetadot_1 sin(theta1) is wrong; it is zero. The
  xdot_b terms of d/dt(dT/dthetadot) and dT/dtheta cancel exactly because gravity and the base
  axis are parallel; the printed term injects power xdot_b thetadot_1^2 ... into the plant.
"""

from __future__ import annotations

import numpy as np
import pytest
from paper_model import paper_dynamics, paper_terms
from scipy.integrate import solve_ivp

from oscarm.coordinates import paper_permutation

TOL = 1e-12


def ours_in_paper_order(case, q, v):
    perm = paper_permutation(case.description.joint_names)
    M = case.compiled.M(q)[np.ix_(perm, perm)]
    nle = case.compiled.nle(q, v)[perm]
    return M, nle, perm


def test_printed_terms_term_by_term(case):
    p = case.description.params.values()
    perm = paper_permutation(case.description.joint_names)
    agree = {k: True for k in ("M_r", "M_br", "M_b/r", "C_r", "C_br", "C_b/r")}
    corrected_agree = dict(agree)
    for q, v in zip(case.q, case.v):
        M, nle, _ = ours_in_paper_order(case, q, v)
        ours = {"M_r": M[:2, :2], "M_br": M[2, :2], "M_b/r": M[2, 2] - p["Mb"], "C_r": nle[:2],
                "C_br": nle[2], "C_b/r": np.zeros(2)}
        # C_r and C_b/r are summed in the joint rows: compare C_r + C_b/r with ours.
        for corrected, table in ((False, agree), (True, corrected_agree)):
            t = paper_terms(q[perm], v[perm], p, corrected)
            t["C_r"] = t["C_r"] + t["C_b/r"]
            t["C_b/r"] = t["C_b/r"]
            for key in table:
                scale = max(1.0, np.max(np.abs(ours[key])))
                if np.max(np.abs(np.asarray(t[key]) - ours[key])) > TOL * scale:
                    table[key] = False
    # As printed: the inertia terms agree; C_br (gravity) and C_b/r do not, which also spoils
    # the joint rows C_r + C_b/r whenever the base moves.
    assert agree == {"M_r": True, "M_br": True, "M_b/r": True, "C_r": False, "C_br": False, "C_b/r": False}
    assert all(corrected_agree.values()), corrected_agree


def test_printed_C_r_alone_agrees(case):
    """Without the C_b/r term, the printed C_r equals our joint rows."""
    p = case.description.params.values()
    for q, v in zip(case.q, case.v):
        _, nle, perm = ours_in_paper_order(case, q, v)
        t = paper_terms(q[perm], v[perm], p)
        np.testing.assert_allclose(t["C_r"], nle[:2], rtol=0, atol=TOL * max(1, np.abs(nle[:2]).max()))


def point_mass_energy(x, xdot, p):
    """T and V from the positions of the three point masses (paper order, independent of both)."""
    th1, th2, xb = x
    d1, d2, dxb = xdot
    y1 = xb + p["a1"] * np.sin(th1)
    y2 = y1 + p["a2"] * np.sin(th1 + th2)
    v1 = np.array([-p["a1"] * np.sin(th1) * d1, dxb + p["a1"] * np.cos(th1) * d1])
    v2 = v1 + p["a2"] * (d1 + d2) * np.array([-np.sin(th1 + th2), np.cos(th1 + th2)])
    T = 0.5 * (p["Mb"] * dxb**2 + p["m1"] * v1 @ v1 + p["m2"] * v2 @ v2)
    V = p["g"] * (p["Mb"] * xb + p["m1"] * y1 + p["m2"] * y2) + 0.5 * p["Kb"] * xb**2
    return T, V


def test_inertia_is_the_polarised_kinetic_energy(case):
    """M_ij = T(e_i + e_j) - T(e_i) - T(e_j) for the quadratic form T = v^T M v / 2."""
    p = case.description.params.values()
    e = np.eye(3)
    for q in case.q[:30]:
        M, _, perm = ours_in_paper_order(case, q, np.zeros(3))
        x = q[perm]
        def T(v):
            return point_mass_energy(x, v, p)[0]
        ref = np.array([[T(e[i] + e[j]) - T(e[i]) - T(e[j]) if i != j else 2 * T(e[i]) for j in range(3)] for i in range(3)])
        np.testing.assert_allclose(M, ref, rtol=0, atol=1e-12 * max(1, np.abs(ref).max()))


def test_compiled_energy_matches_point_masses(case):
    p = case.description.params.values()
    perm = paper_permutation(case.description.joint_names)
    for q, v in zip(case.q[:30], case.v[:30]):
        E = case.compiled.energy(q, v)
        T, V = point_mass_energy(q[perm], v[perm], p)
        assert abs(E["kinetic"] - T) <= 1e-12 * max(1, T)
        assert abs(E["potential_gravity"] + E["potential_spring"] - V) <= 1e-12 * max(1, abs(V))


def _energy_drift(accel, x0, v0, p, horizon=5.0):
    """Integrate xddot = accel(x, xdot) (paper order) and return (max |E - E0|, peak T)."""
    n = len(x0)

    def rhs(_, s):
        return np.concatenate([s[n:], accel(s[:n], s[n:])])

    sol = solve_ivp(rhs, (0.0, horizon), np.concatenate([x0, v0]), method="DOP853",
                    rtol=1e-12, atol=1e-12, dense_output=False, t_eval=np.linspace(0, horizon, 501))
    assert sol.success
    energies = [point_mass_energy(s[:n], s[n:], p) for s in sol.y.T]
    E = np.array([T + V for T, V in energies])
    return np.max(np.abs(E - E[0])), max(T for T, _ in energies)


@pytest.mark.slow
def test_energy_balance_settles_the_disagreements(default_case):
    """Unforced, undamped plant: ours and the corrected terms conserve energy, the printed do not."""
    case = default_case
    p = dict(case.description.params.values(), Cb=0.0)
    perm = paper_permutation(case.description.joint_names)
    inv = np.argsort(perm)
    x0 = np.array([np.pi / 4, np.pi / 2, -0.02])
    v0 = np.array([1.5, -2.0, 0.4])

    def ours(x, xdot):
        q, v = x[inv], xdot[inv]
        return case.compiled.aba(q, v, -case.compiled.K() @ q)[perm]

    def paper(corrected):
        def accel(x, xdot):
            M, C, K = paper_dynamics(x, xdot, p, corrected)
            return np.linalg.solve(M, -C - K @ x)
        return accel

    drift, peak = _energy_drift(ours, x0, v0, p)
    assert drift <= 1e-8 * peak, (drift, peak)
    drift, peak = _energy_drift(paper(True), x0, v0, p)
    assert drift <= 1e-8 * peak, (drift, peak)
    drift, peak = _energy_drift(paper(False), x0, v0, p)
    assert drift > 1e-3 * peak, (drift, peak)
