"""Compiled C against Pinocchio numeric and against CasADi's virtual machine.

Tolerances, per term and state: ||compiled - reference||_inf <= tol * max(1, ||reference||_inf)
with tol = 1e-10 against Pinocchio (a different evaluation order of the same algorithms) and
tol = 1e-12 against the CasADi virtual machine (the same expression graph, compiled).
"""

from __future__ import annotations

import json

import casadi as ca
import numpy as np
import pinocchio as pin
from conftest import assert_close

TOL_PINOCCHIO = 1e-10
TOL_VM = 1e-12


def pinocchio_terms(case, q, v, a):
    """Every term at one state from numeric Pinocchio, in the compiled functions' layout."""
    model = case.pin_model
    data = model.createData()
    tip = model.getFrameId(case.description.params.tip_frame)
    rows = list(case.description.task_rows)
    M = pin.crba(model, data, q).copy()
    M = np.triu(M) + np.triu(M, 1).T
    out = {
        "M": M,
        "nle": pin.nonLinearEffects(model, data, q, v).copy(),
        "g": pin.computeGeneralizedGravity(model, data, q).copy(),
        "C": pin.computeCoriolisMatrix(model, data, q, v).copy(),
        "rnea": pin.rnea(model, data, q, v, a).copy(),
        "aba": pin.aba(model, data, q, v, a).copy(),
    }
    pin.computeJointJacobians(model, data, q)
    pin.updateFramePlacements(model, data)
    J6 = pin.getFrameJacobian(model, data, tip, pin.LOCAL_WORLD_ALIGNED)
    out["J"] = J6[rows, :]
    pin.computeJointJacobiansTimeVariation(model, data, q, v)
    dJ6 = pin.getFrameJacobianTimeVariation(model, data, tip, pin.LOCAL_WORLD_ALIGNED)
    out["Jdot"] = dJ6[rows, :]
    # Jdot v as Pinocchio's classical tip acceleration at zero joint acceleration.
    pin.forwardKinematics(model, data, q, v, np.zeros(model.nv))
    bias = pin.getFrameClassicalAcceleration(model, data, tip, pin.LOCAL_WORLD_ALIGNED)
    out["Jdotv"] = np.concatenate([bias.linear, bias.angular])[rows]
    pin.framesForwardKinematics(model, data, q)
    out["tip_placement"] = data.oMf[tip].homogeneous.copy()
    out["tip"] = data.oMf[tip].translation[rows].copy()
    return out


def test_compiled_matches_pinocchio(case):
    c = case.compiled
    refs = [pinocchio_terms(case, q, v, a) for q, v, a in zip(case.q, case.v, case.a)]
    compiled = {
        "M": c.M(case.q),
        "nle": c.nle(case.q, case.v),
        "g": c.g(case.q),
        "C": c.C(case.q, case.v),
        "rnea": c.rnea(case.q, case.v, case.a),
        # aba(q, v, tau) at tau = a: any torque vector will do for the comparison.
        "aba": c.aba(case.q, case.v, case.a),
        "J": c.J(case.q),
        "Jdot": c.Jdot(case.q, case.v),
        "Jdotv": c.Jdotv(case.q, case.v),
        "tip_placement": c.tip_placement(case.q),
        "tip": c.tip(case.q),
    }
    for name, values in compiled.items():
        assert_close(values, np.array([r[name] for r in refs]), TOL_PINOCCHIO, f"{case.name} {name}")
    assert_close(compiled["Jdotv"], np.einsum("kij,kj->ki", compiled["Jdot"], case.v), TOL_PINOCCHIO, "Jdotv = Jdot v")


def test_terms_function_matches_single_terms(case):
    """`terms` is a separate C function (its own common subexpressions): equal to 1e-14."""
    c = case.compiled
    terms = c.terms(case.q, case.v)
    for name in ("M", "g", "J", "tip"):
        assert_close(terms[name], getattr(c, name)(case.q), 1e-14, name)
    for name in ("nle", "C", "Jdot"):
        assert_close(terms[name], getattr(c, name)(case.q, case.v), 1e-14, name)


def test_batch_equals_one_state_at_a_time(case):
    """The reference batch path runs the single-state C function: bit for bit. The fast path
    (8 states per vector, inline sin/cos) agrees to 1e-13."""
    c = case.compiled
    sig = c.signatures["terms"]
    n = len(case.q)
    reference = [np.empty((n, r * k)) for _, (r, k) in sig.outputs]
    c.batch("terms", case.q, case.v, out=reference, path="reference")
    fast = c.terms(case.q, case.v)
    for i in (0, 17, 99):
        single = c.terms(case.q[i], case.v[i])
        for k, (name, value) in enumerate(single.items()):
            np.testing.assert_array_equal(reference[k][i], np.ravel(value))
            assert_close(fast[name][i][None], value[None], 1e-13, f"{case.name} fast {name}")
    for k, (name, _) in enumerate(sig.outputs):
        assert_close(fast[name].reshape(n, -1), reference[k], 1e-13, f"{case.name} fast vs reference {name}")


def test_compiled_matches_casadi_virtual_machine(case):
    c = case.compiled
    serialized = json.loads((c.folder / "functions.json").read_text())
    for name, text in serialized.items():
        fn = ca.Function.deserialize(text)
        in_names = fn.name_in()
        sources = {"q": case.q, "v": case.v, "a": case.a, "tau": case.a}
        args = [sources[n] for n in in_names]
        compiled = c.evaluate(name, *args)
        if not isinstance(compiled, dict):
            compiled = {fn.name_out(0): compiled}
        if not in_names:  # K and D: constant
            vm = fn()
            for out in fn.name_out():
                assert_close(compiled[out][None], np.array(vm[out])[None], TOL_VM, f"{case.name} {name}.{out}")
            continue
        for out in fn.name_out():
            vm = np.array([np.array(fn(*[x[i] for x in args])[fn.name_out().index(out)] if len(fn.name_out()) > 1
                                    else fn(*[x[i] for x in args])).reshape(compiled[out].shape[1:] or ())
                           for i in range(len(case.q))])
            assert_close(compiled[out], vm, TOL_VM, f"{case.name} {name}.{out}")


def test_K_and_D_come_from_the_parameter_file(case):
    c = case.compiled
    params = case.description.params.values()
    K = np.zeros((case.nq, case.nq))
    K[case.base, case.base] = params["Kb"]
    D = np.zeros((case.nq, case.nq))
    D[case.base, case.base] = params["Cb"]
    np.testing.assert_array_equal(c.K(), K)
    np.testing.assert_array_equal(c.D(), D)


def test_yourdfpy_forward_kinematics_matches_pinocchio(default_case):
    case = default_case
    robot = case.description.robot
    for q in case.q[:20]:
        robot.update_cfg(dict(zip(case.description.joint_names, q)))
        T = robot.get_transform(case.description.params.tip_frame, robot.base_link)
        np.testing.assert_allclose(case.compiled.tip_placement(q), T, atol=1e-12)


def test_parametric_equals_baked(case):
    """The parametric function at p equals the baked function generated with p (1e-13)."""
    import oscarm

    parametric = oscarm.compile_model(parametric=True)
    p = case.description.params.vector()
    baked = case.compiled
    for name in ("M", "nle", "g", "C", "J", "Jdot", "Jdotv", "tip", "rnea", "aba"):
        args = {"M": (case.q,), "g": (case.q,), "J": (case.q,), "tip": (case.q,),
                "rnea": (case.q, case.v, case.a), "aba": (case.q, case.v, case.a)}.get(name, (case.q, case.v))
        assert_close(parametric.evaluate(name, *args, p=p), baked.evaluate(name, *args), 1e-13, f"{case.name} {name}")
    np.testing.assert_array_equal(parametric.K(p=p), baked.K())
    np.testing.assert_array_equal(parametric.D(p=p), baked.D())


def test_parametric_compiled_matches_its_virtual_machine(case):
    """The parametric build against its own serialized Functions, at this case's parameters."""
    import oscarm

    parametric = oscarm.compile_model(parametric=True)
    p = case.description.params.vector()
    serialized = json.loads((parametric.folder / "functions.json").read_text())
    names = ",".join(parametric.parameter_names)
    sources = {"q": case.q, "v": case.v, "a": case.a, "tau": case.a}
    for name in ("M", "nle", "C", "J", "Jdot", "Jdotv", "aba"):
        fn = ca.Function.deserialize(serialized[name])
        assert fn.name_in()[-1] == f"p({names})"
        args = [sources[n] for n in fn.name_in()[:-1]]
        vm = np.array([np.array(fn(*[x[i] for x in args], p)) for i in range(len(case.q))])
        compiled = parametric.evaluate(name, *args, p=p)
        assert_close(compiled, vm.reshape(compiled.shape), TOL_VM, f"{case.name} parametric {name}")
