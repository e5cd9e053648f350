"""Compiled dynamics from Python: one state, a batch, the lean call, against Pinocchio."""

import numpy as np
import pinocchio as pin

import oscarm
from oscarm.urdf import load_description

model = oscarm.compile_model()                     # generate (or reuse) and load
q = np.array([0.0, np.pi / 4, np.pi / 2])          # [x_b (m), theta1 (rad), theta2 (rad)]
v = np.array([0.05, 0.5, -0.5])

terms = model.terms(q, v)
print("joints:", model.joint_names)
print("M =\n", terms["M"])
print("H = tip(q) =", terms["tip"], "m")

# The same terms from numeric Pinocchio.
reference = load_description().pinocchio_model()
data = reference.createData()
M = pin.crba(reference, data, q)
assert np.allclose(terms["M"], np.triu(M) + np.triu(M, 1).T, atol=1e-12)
assert np.allclose(terms["nle"], pin.nonLinearEffects(reference, data, q, v), atol=1e-12)

# A batch of states, and the lean style with preallocated buffers.
Q = np.random.default_rng(0).uniform(-1, 1, (10_000, 3))
print("batch M:", model.M(Q).shape)
ws = model.workspace("terms")
M_lean = ws(q, v)[0]
assert np.array_equal(M_lean, terms["M"])
print("compiled dynamics agree with Pinocchio")
