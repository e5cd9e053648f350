"""The paper's printed closed-form model (Section 2.1) as a controller estimate for ACCTC.

Eq. 20 lets the controller use approximations of M J+, C and K. This module builds them from
the terms the paper prints, either *as printed* or *as corrected* (C_b/r = 0 and the base's
weight (Mb + m1 + m2) g in C_br instead of (m1 + m2) g x_b; see the README and
tests/test_paper_terms.py). It exists only to be that estimate: nothing else in oscarm uses it,
and the plant is always Pinocchio's model.

The functions have the signatures of :data:`oscarm.symbolic.SIGNATURES` (with ``p``) in the
model's coordinate order, so they drop into the closed loop in place of the derived ones.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from oscarm.coordinates import PAPER_ORDER, paper_permutation
from oscarm.errors import InvalidValue

REQUIRED_PARAMETERS = ("a1", "a2", "m1", "m2", "Mb", "Kb", "Cb", "g")


def paper_functions(symbolic, corrected: bool) -> dict[str, ca.Function]:
    """M, nle, K, D, J, Jdot, Jdot v and tip of the printed (or corrected) model, taking (.., p)."""
    names = symbolic.parameter_names
    joints = symbolic.description.joint_names
    if not set(REQUIRED_PARAMETERS) <= set(names) or sorted(joints) != sorted(PAPER_ORDER):
        raise InvalidValue("the paper's printed model applies to the default 2R-on-spring-base model only")
    if tuple(symbolic.description.params.task_axes) != ("x", "y"):
        raise InvalidValue("the paper's printed model has task axes x, y")
    nq = 3
    q = ca.SX.sym("q", nq)
    v = ca.SX.sym("v", nq)
    p = ca.SX.sym("p", len(names))
    P = {n: p[i] for i, n in enumerate(names)}
    a1, a2, m1, m2, Mb, g = P["a1"], P["a2"], P["m1"], P["m2"], P["Mb"], P["g"]
    i1, i2, ib = (joints.index(n) for n in PAPER_ORDER)
    th1, th2, xb = q[i1], q[i2], q[ib]
    d1, d2, dxb = v[i1], v[i2], v[ib]
    c1, s1, c2, s2 = ca.cos(th1), ca.sin(th1), ca.cos(th2), ca.sin(th2)
    c12, s12 = ca.cos(th1 + th2), ca.sin(th1 + th2)

    # Paper order [theta1, theta2, x_b] first, then permuted into the model's order.
    M_r = ca.blockcat([[(m1 + m2) * a1**2 + m2 * a2**2 + 2 * m2 * a1 * a2 * c2, m2 * a2**2 + m2 * a1 * a2 * c2],
                       [m2 * a2**2 + m2 * a1 * a2 * c2, m2 * a2**2]])
    M_br = ca.horzcat((m1 + m2) * a1 * c1 + m2 * a2 * c12, m2 * a2 * c12)
    M_paper = ca.blockcat([[M_r, M_br.T], [M_br, ca.reshape(Mb + m1 + m2, 1, 1)]])
    C_r = ca.vertcat(
        -m2 * a1 * a2 * (2 * d1 * d2 + d2**2) * s2 + (m1 + m2) * g * a1 * c1 + m2 * g * a2 * c12,
        m2 * a1 * a2 * d1**2 * s2 + m2 * g * a2 * c12,
    )
    velocity = -(m1 + m2) * a1 * d1**2 * s1 - m2 * a2 * (d1 + d2) ** 2 * s12
    if corrected:
        C_br = velocity + (Mb + m1 + m2) * g
        C_b_r = ca.vertcat(0, 0)
    else:
        C_br = velocity + (m1 + m2) * g * xb
        C_b_r = ca.vertcat(-(m1 + m2) * a1 * dxb * d1 * s1, 0)
    nle_paper = ca.vertcat(C_r + C_b_r, C_br)

    # Model coordinate i is paper coordinate order[i] (the inverse of the one mapping).
    order = [int(k) for k in np.argsort(paper_permutation(joints))]
    M = ca.SX.zeros(nq, nq)
    nle = ca.SX.zeros(nq)
    for i in range(nq):
        nle[i] = nle_paper[order[i]]
        for j in range(nq):
            M[i, j] = M_paper[order[i], order[j]]
    K = ca.SX.zeros(nq, nq)
    K[ib, ib] = P["Kb"]
    D = ca.SX.zeros(nq, nq)
    D[ib, ib] = P["Cb"]
    tip = ca.vertcat(a1 * c1 + a2 * c12, a1 * s1 + a2 * s12 + xb)  # Eq. 30
    J = ca.jacobian(tip, q)
    Jdot = ca.jtimes(J, q, v)
    pn = f"p({','.join(names)})"
    return {
        "M": ca.Function("M", [q, p], [M], ["q", pn], ["M"]),
        "nle": ca.Function("nle", [q, v, p], [nle], ["q", "v", pn], ["nle"]),
        "K": ca.Function("K", [p], [K], [pn], ["K"]),
        "D": ca.Function("D", [p], [D], [pn], ["D"]),
        "J": ca.Function("J", [q, p], [J], ["q", pn], ["J"]),
        "Jdot": ca.Function("Jdot", [q, v, p], [Jdot], ["q", "v", pn], ["Jdot"]),
        "Jdotv": ca.Function("Jdotv", [q, v, p], [ca.mtimes(Jdot, v)], ["q", "v", pn], ["Jdotv"]),
        "tip": ca.Function("tip", [q, p], [tip], ["q", pn], ["tip"]),
    }
