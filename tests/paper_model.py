"""The paper's printed closed-form terms of Section 2.1, typed in independently of oscarm.

Order and symbols are the paper's: x = [theta1, theta2, x_b]. `corrected=True` applies the two
corrections that tests/test_paper_terms.py establishes: C_b/r = 0 and the base's gravity term
(Mb + m1 + m2) g in place of the printed (m1 + m2) g x_b.
"""

from __future__ import annotations

import numpy as np


def paper_terms(x, xdot, p, corrected=False):
    """Return dict with M_r (2x2), M_br (1x2), M_b/r (scalar), C_r (2,), C_br, C_b/r (2,)."""
    th1, th2, xb = x
    dth1, dth2, dxb = xdot
    a1, a2, m1, m2, g = p["a1"], p["a2"], p["m1"], p["m2"], p["g"]
    c1, s1 = np.cos(th1), np.sin(th1)
    c2, s2 = np.cos(th2), np.sin(th2)
    c12, s12 = np.cos(th1 + th2), np.sin(th1 + th2)
    M_r = np.array([
        [(m1 + m2) * a1**2 + m2 * a2**2 + 2 * m2 * a1 * a2 * c2, m2 * a2**2 + m2 * a1 * a2 * c2],
        [m2 * a2**2 + m2 * a1 * a2 * c2, m2 * a2**2],
    ])
    M_br = np.array([(m1 + m2) * a1 * c1 + m2 * a2 * c12, m2 * a2 * c12])
    M_b_r = m1 + m2
    C_r = np.array([
        -m2 * a1 * a2 * (2 * dth1 * dth2 + dth2**2) * s2 + (m1 + m2) * g * a1 * c1 + m2 * g * a2 * c12,
        m2 * a1 * a2 * dth1**2 * s2 + m2 * g * a2 * c12,
    ])
    velocity = -(m1 + m2) * a1 * dth1**2 * s1 - m2 * a2 * (dth1 + dth2) ** 2 * s12
    if corrected:
        C_br = velocity + (p["Mb"] + m1 + m2) * g
        C_b_r = np.zeros(2)
    else:
        C_br = velocity + (m1 + m2) * g * xb
        C_b_r = np.array([-(m1 + m2) * a1 * dxb * dth1 * s1, 0.0])
    return {"M_r": M_r, "M_br": M_br, "M_b/r": M_b_r, "C_r": C_r, "C_br": C_br, "C_b/r": C_b_r}


def paper_dynamics(x, xdot, p, corrected=False):
    """Eq. 3 assembled in the paper's order: (M (3x3), C vector (3,), K (3x3))."""
    t = paper_terms(x, xdot, p, corrected)
    M = np.zeros((3, 3))
    M[:2, :2] = t["M_r"]
    M[:2, 2] = t["M_br"]
    M[2, :2] = t["M_br"]
    M[2, 2] = p["Mb"] + t["M_b/r"]
    C = np.zeros(3)
    C[:2] = t["C_r"] + t["C_b/r"]
    C[2] = p["Cb"] * xdot[2] + t["C_br"]
    K = np.zeros((3, 3))
    K[2, 2] = p["Kb"]
    return M, C, K
