"""Symbolic dynamics: Pinocchio's algorithms on CasADi symbols, as named casadi Functions.

The C++ bridge (``bridge.cpp``) runs crba, nonLinearEffects, computeGeneralizedGravity,
computeCoriolisMatrix, rnea, aba, the energies, the tip's frame Jacobian and its time
variation, and forward kinematics on ``ModelTpl<casadi::SX>``. This module feeds it the model
and assembles the paper's terms from its results (Eq. 4): ``M(q)``, ``nle(q, v)`` (the paper's
vector C(x, xdot): Coriolis, centrifugal and gravity), ``g(q)``, the Coriolis matrix
``C(q, v)`` with ``C v + g = nle``, the stiffness ``K`` and damping ``D``, the task Jacobian
``J(q)`` (Eq. 6), its time derivative ``Jdot(q, v)`` (Eq. 7) and the tip position ``tip(q)``
(the task coordinates H of Eq. 5; Eq. 30 for the default model). J and Jdot have one row per
task axis: the linear rows of the tip frame's Jacobian in LOCAL_WORLD_ALIGNED for x, y, z and
its angular rows for rx, ry, rz; ``tip`` has the position axes' rows only (the orientation is
``tip_placement``'s rotation block; the closed loop measures it from the start orientation).

Two variants share every name and signature: *baked* (the parameter values are constants of the
code) and *parametric* (one more input ``p``, the parameter vector in file order).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from oscarm.errors import InvalidValue, OscarmError
from oscarm.symbolic import _bridge
from oscarm.urdf.description import ModelDescription, expand_xacro

#: Functions every SymbolicModel has: name -> (input names, output names). K and D are constant.
SIGNATURES: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "M": (("q",), ("M",)),
    "nle": (("q", "v"), ("nle",)),
    "g": (("q",), ("g",)),
    "C": (("q", "v"), ("C",)),
    "K": ((), ("K",)),
    "D": ((), ("D",)),
    "J": (("q",), ("J",)),
    "Jdot": (("q", "v"), ("Jdot",)),
    "Jdotv": (("q", "v"), ("Jdotv",)),
    "tip": (("q",), ("tip",)),
    "tip_placement": (("q",), ("tip_placement",)),
    "rnea": (("q", "v", "a"), ("tau",)),
    "aba": (("q", "v", "tau"), ("a",)),
    "energy": (("q", "v"), ("kinetic", "potential_gravity", "potential_spring", "total")),
    "terms": (
        ("q", "v"),
        ("M", "nle", "g", "C", "J", "Jdot", "tip"),
    ),
}

_AFFINE_RTOL = 1e-12


def spd_solve(A, B):
    """X with A X = B for a symmetric positive-definite A.

    CasADi's LDL^T factorisation on symbols (no numerical pivoting, no square roots; the
    ordering is the sparsity pattern's), which a positive-definite A allows: about a third of
    the operations of ``casadi.solve``'s QR (9 x 9 with one right-hand side: 492 instructions
    against 1,800). Only A's upper triangle is read. A singular A (J J^T at a singular pose)
    gives infinities or NaN, as the inverse did before: the closed loop flags the run as
    diverged.

    Parameters
    ----------
    A : casadi.SX, shape (n, n)
        Symmetric positive (semi-)definite, e.g. a joint-space inertia M or J M^-1 J^T.
    B : casadi.SX or casadi.DM, shape (n, k)

    Returns
    -------
    casadi.SX, shape (n, k)
    """
    # Dense: a structurally zero entry (a task row no joint moves) would leave the pattern
    # asymmetric, which the factorisation refuses.
    D, LT, p = ca.ldl(ca.densify(A))
    return ca.ldl_solve(B, D, LT, p)


def field_labels(description: ModelDescription) -> list[str]:
    """Human-readable names of the entries of :meth:`ModelDescription.fields`."""
    labels = []

    def placement(prefix):
        for c in range(3):
            for r in range(3):
                labels.append(f"{prefix}.R[{r},{c}]")
        labels.extend(f"{prefix}.t.{a}" for a in "xyz")

    for name in description.joint_names:
        placement(f"{name}.placement")
        labels.append(f"{name}.body.mass")
        labels.extend(f"{name}.body.lever.{a}" for a in "xyz")
        labels.extend(f"{name}.body.I.{c}" for c in ("xx", "xy", "yy", "xz", "yz", "zz"))
    placement(f"{description.params.tip_frame}.placement")
    labels.extend(f"gravity.{a}" for a in "xyz")
    return labels


@dataclass(frozen=True)
class FieldMap:
    """The model's numeric fields as an affine function of the parameters: f(p) = c + A p.

    URDF fixed joints are merged by Pinocchio, so one physical length can appear in several
    model fields (the tip frame and the last body's lever, say); the map is derived from the
    xacro itself by expanding it at perturbed parameter values, and checked at a further point,
    so no field is mapped by hand. Fields that are not affine in the parameters (an inertia
    tensor m*l^2/12, a lever merged from two masses) are refused by name.
    """

    c: np.ndarray
    A: np.ndarray
    labels: tuple[str, ...]
    parameter_names: tuple[str, ...]

    def describe(self) -> list[str]:
        """One line per field that depends on a parameter, e.g. ``theta2.placement.t.x = a1``."""
        lines = []
        for i, label in enumerate(self.labels):
            terms = [
                {1.0: "", -1.0: "-"}.get(a, f"{a:.17g}*") + name
                for a, name in zip(self.A[i], self.parameter_names)
                if a != 0.0
            ]
            if terms:
                const = f"{self.c[i]:.17g} + " if self.c[i] != 0.0 else ""
                lines.append(f"{label} = {const}{' + '.join(terms)}".replace("+ -", "- "))
        return lines


def derive_field_map(description: ModelDescription) -> FieldMap:
    """Derive the affine map from parameters to model fields (see :class:`FieldMap`)."""
    pset = description.params
    names = pset.names
    p0 = pset.vector()
    f0 = description.fields()
    structure = description.structure

    def fields_at(values: np.ndarray) -> np.ndarray:
        params = pset.with_values(dict(zip(names, values)))
        probe = ModelDescription(params, expand_xacro(params))
        if probe.structure != structure:
            raise InvalidValue(f"{pset.xacro}: the joint tree changes with the parameter values")
        return probe.fields()

    A = np.zeros((f0.size, p0.size))
    for k in range(p0.size):
        step = 0.5 * abs(p0[k]) if p0[k] != 0.0 else 1.0
        pk = p0.copy()
        pk[k] += step
        A[:, k] = (fields_at(pk) - f0) / step
    # The coefficients are mostly exact integers (a length enters as 1 * a1); snap rounding noise.
    snapped = np.round(A)
    close = np.abs(A - snapped) <= 1e-9 * np.maximum(1.0, np.abs(A))
    A = np.where(close, snapped, A)
    c = f0 - A @ p0
    c[np.abs(c) <= 1e-15 * np.maximum(1.0, np.abs(f0))] = 0.0

    u = np.sin(np.arange(1, p0.size + 1) * 1.7)  # a fixed point off every probe axis
    p1 = np.where(p0 != 0.0, p0 * (1.0 + 0.3 * u), 0.7 + 0.3 * u)
    f1 = fields_at(p1)
    bad = np.abs(c + A @ p1 - f1) > _AFFINE_RTOL * np.maximum(1.0, np.abs(f1))
    labels = field_labels(description)
    if bad.any():
        which = [labels[i] for i in np.flatnonzero(bad)[:4]]
        # Pinocchio merges links joined by fixed joints into one body: a mass parameter on one of
        # them moves the body's centre of mass, m1 c1 + m2 c2 over m1 + m2, which no affine map holds.
        merged = next((label.partition(".body.lever.")[0] for label in which if ".body.lever." in label), None)
        cause = ("; a mass parameter on a link that a fixed joint merges with another link of another centre of mass "
                 "(a carriage under an arm's root link) moves their joint centre of mass: give that link the other's "
                 f"centre of mass{_others_centre(merged, labels, A, p0, f0, fields_at)}" if merged else "")
        raise InvalidValue(f"{pset.xacro}: model field(s) {', '.join(which)} are not affine in the parameters{cause}; "
                           "the parametric variant needs point masses and lengths (use the baked variant)")
    return FieldMap(c=c, A=A, labels=tuple(labels), parameter_names=names)


def _others_centre(body: str, labels: list[str], A: np.ndarray, p0: np.ndarray, f0: np.ndarray, fields_at) -> str:
    """The centre of mass of what a mass parameter's link is merged with in ``body`` (joint
    ``body``'s), for the refusal to name: from the merged mass and lever at two values of the
    parameter, m L = m_p c_p + m_o c_o with m_p = a p the parameter's part of the mass."""
    i_mass = labels.index(f"{body}.body.mass")
    i_lever = [labels.index(f"{body}.body.lever.{a}") for a in "xyz"]
    ks = np.flatnonzero(A[i_mass])
    if ks.size != 1:
        return ""
    k, a = int(ks[0]), float(A[i_mass, ks[0]])
    step = 0.5 * abs(p0[k]) if p0[k] != 0.0 else 1.0
    p1 = p0.copy()
    p1[k] += step
    f1 = fields_at(p1)
    m0, m1 = f0[i_mass], f1[i_mass]
    own = (m1 * f1[i_lever] - m0 * f0[i_lever]) / (a * step)  # the parameter link's centre
    other = m0 - a * p0[k]
    if other <= 0.0:
        return ""
    centre = (m0 * f0[i_lever] - a * p0[k] * own) / other
    return (f", ({', '.join(repr(float(x)) for x in centre)}) m in the frame of joint {body!r}'s child link "
            f"(its mass {other:.6g} kg)")


@dataclass(frozen=True)
class SymbolicModel:
    """Named casadi Functions of one model variant.

    Attributes
    ----------
    description : ModelDescription
    parametric : bool
        True if every Function takes the parameter vector ``p`` as its last input; that input
        is named ``p(<names in order>)``, e.g. ``p(a1,a2,m1,m2,Mb,Kb,Cb,g,x_b_range)``.
    parameter_names : tuple of str
        Names of the entries of ``p`` in order (empty for the baked variant).
    functions : dict of str to casadi.Function
        The terms listed in :data:`SIGNATURES`, each with named inputs and outputs.
    field_map : FieldMap or None
        How the parameters enter the model (parametric variant only).
    """

    description: ModelDescription
    parametric: bool
    parameter_names: tuple[str, ...]
    functions: dict[str, ca.Function] = field(default_factory=dict)
    field_map: FieldMap | None = None

    def __getitem__(self, name: str) -> ca.Function:
        return self.functions[name]

    @property
    def joint_names(self) -> tuple[str, ...]:
        """Coordinate names in model order."""
        return self.description.joint_names


def derive(description: ModelDescription, *, parametric: bool = False) -> SymbolicModel:
    """Derive every term of the dynamics of a model symbolically.

    Parameters
    ----------
    description : ModelDescription
        The checked model (:func:`oscarm.urdf.load_description`).
    parametric : bool, default False
        If True, masses, lengths, stiffness, damping and gravity stay symbols: every Function
        takes the parameter vector ``p`` (shape (n_parameters,), file order) as last input.

    Returns
    -------
    SymbolicModel
    """
    pset = description.params
    structure = description.structure
    nq = description.nq
    names = pset.names
    if parametric:
        fmap = derive_field_map(description)
        p = ca.SX.sym("p", len(names))
        fields = ca.DM(fmap.c) + ca.mtimes(ca.DM(fmap.A), p)
        fields_fn = ca.Function("fields", [p], [fields], ["p"], ["fields"])
        value = {n: p[i] for i, n in enumerate(names)}
        # The input's name records the order of the parameter vector, e.g. "p(a1,a2,m1,...)".
        extra_in, extra_names = [p], [f"p({','.join(names)})"]
    else:
        fmap = None
        fields_fn = ca.Function("fields", [], [ca.DM(description.fields())], [], ["fields"])
        value = {n: ca.SX(v) for n, v in pset.values().items()}
        extra_in, extra_names = [], []

    try:
        raw = _bridge.derive(
            list(structure.joint_types),
            [list(a) for a in structure.joint_axes],
            list(structure.parents),
            list(structure.joint_names),
            structure.tip_parent_joint,
            structure.tip_frame,
            fields_fn.serialize(),
        )
    except (ValueError, RuntimeError) as exc:
        raise OscarmError(f"symbolic derivation failed: {exc}") from None
    raw = {k: ca.Function.deserialize(s) for k, s in raw.items()}

    q = ca.SX.sym("q", nq)
    v = ca.SX.sym("v", nq)
    a = ca.SX.sym("a", nq)
    tau = ca.SX.sym("tau", nq)

    def call(name, *args):
        return raw[name](*args, *extra_in)

    # Mimic joints: the bridge derives every joint as a coordinate; the model's coordinates are
    # q_all = S q + c (a mimic joint's row is its scaling times the joint it follows, plus its
    # offset), so M = S' M_all S, the generalised forces S' f_all, J = J_all S: the mimic
    # joint's effort acts on the joint it follows, as Pinocchio's mimic joints do.
    if structure.mimic:
        S, c = (ca.DM(x) for x in structure.mimic_map())
        q_all, v_all, a_all = ca.mtimes(S, q) + c, ca.mtimes(S, v), ca.mtimes(S, a)
        call_all = call

        def call_reduced(name, *args):
            mapped = [q_all if x is q else v_all if x is v else a_all if x is a else x for x in args]
            out = call_all(name, *mapped)
            if name in ("M", "C"):
                return ca.mtimes([S.T, out, S])
            if name in ("nle", "g", "rnea"):
                return ca.mtimes(S.T, out)
            if name in ("J6", "Jdot6"):
                return ca.mtimes(out, S)
            return out

        call = call_reduced

    coordinates = description.joint_names
    K = ca.SX.zeros(nq, nq)
    for joint, pname in pset.springs.items():
        i = coordinates.index(joint)
        K[i, i] = value[pname]
    D = ca.SX.zeros(nq, nq)
    for joint, pname in pset.dampers.items():
        i = coordinates.index(joint)
        D[i, i] = value[pname]
    # The URDF's own viscous damping (<dynamics damping>), a constant of the model; a mimic
    # joint's acts on the joint it follows (S' D_all S).
    if structure.mimic:
        S_map = ca.DM(structure.mimic_map()[0])
        D_all = ca.DM.zeros(len(structure.joint_names), len(structure.joint_names))
        for joint, damping in description.joint_damping.items():
            D_all[structure.joint_names.index(joint), structure.joint_names.index(joint)] = damping
        D = D + ca.mtimes([S_map.T, D_all, S_map])
    else:
        for joint, damping in description.joint_damping.items():
            D[coordinates.index(joint), coordinates.index(joint)] = damping

    rows = list(description.task_rows)
    # The position rows of the task; a rotational axis has no coordinate of the tip alone (its
    # task coordinate is measured from the start orientation, by the closed loop).
    position_rows = [r for r in rows if r < 3]
    M = call("M", q)
    nle = call("nle", q, v)
    g = call("g", q)
    C = call("C", q, v)
    J = call("J6", q)[rows, :]
    Jdot = call("Jdot6", q, v)[rows, :]
    Jdotv = call("Jdotv6", q, v)[rows]
    placement = call("tip_placement", q)
    tip = placement[position_rows, 3]
    T = call("kinetic_energy", q, v)
    V_gravity = call("potential_energy", q)
    # With mimic joints the articulated-body recursion does not apply: M qdd = tau - nle, solved.
    aba = spd_solve(M, tau - nle) if structure.mimic else call("aba", q, v, tau)
    V_spring = 0.5 * ca.mtimes([q.T, K, q])

    exprs = {
        "M": ([q], [M]),
        "nle": ([q, v], [nle]),
        "g": ([q], [g]),
        "C": ([q, v], [C]),
        "K": ([], [K]),
        "D": ([], [D]),
        "J": ([q], [J]),
        "Jdot": ([q, v], [Jdot]),
        "Jdotv": ([q, v], [Jdotv]),
        "tip": ([q], [tip]),
        "tip_placement": ([q], [placement]),
        "rnea": ([q, v, a], [call("rnea", q, v, a)]),
        "aba": ([q, v, tau], [aba]),
        "energy": ([q, v], [T, V_gravity, V_spring, T + V_gravity + V_spring]),
        "terms": ([q, v], [M, nle, g, C, J, Jdot, tip]),
    }
    functions = {}
    for name, (ins, outs) in exprs.items():
        in_names, out_names = SIGNATURES[name]
        functions[name] = ca.Function(
            name,
            ins + extra_in,
            [ca.densify(o) for o in outs],
            list(in_names) + extra_names,
            list(out_names),
        )
    return SymbolicModel(
        description=description,
        parametric=parametric,
        parameter_names=names if parametric else (),
        functions=functions,
        field_map=fmap,
    )
