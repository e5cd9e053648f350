"""``oscarm verify``: the symbolic-versus-numeric consistency checks, on your own model.

Every generated function of a model (the baked variant, and the parametric one where every
parameter enters affinely) is evaluated at seeded random states within the joint limits and
compared with numeric Pinocchio built independently from the same URDF; then the properties the
derivation must have: J against finite differences of the tip, J-dot against finite differences
of J along v, M symmetric positive definite, C v + g = nle, the fast batch path against single
calls, and the energy balance of the unforced, undamped plant integrated by RK4. A building-layer
module: it generates code and reads the model files.

A continuous joint is one angle in oscarm and two coordinates (cos, sin) in Pinocchio's own
reading of the URDF; the reference maps q to them, v unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy.spatial.transform import Rotation

from oscarm.errors import InvalidValue, OscarmError
from oscarm.generation import generate
from oscarm.records import jsonable
from oscarm.runtime import CompiledModel, load
from oscarm.urdf import frame_index

#: The most random states one verify draws (each costs a Pinocchio evaluation per function:
#: a million take minutes; more is a typo, and would exhaust memory).
MAX_SAMPLES = 1_000_000
#: Relative tolerance against Pinocchio, of the finite-difference checks, of fast against single.
PINOCCHIO_RTOL = 1e-12
FD_RTOL = 1e-6
BATCH_RTOL = 1e-13
#: The energy balance: drift over ENERGY_HORIZON s of RK4 at dt = ENERGY_DT_CYCLES / omega_max,
#: at most ENERGY_RTOL of the kinetic energy's swing.
ENERGY_HORIZON = 0.1
ENERGY_DT_CYCLES = 0.01
ENERGY_RTOL = 1e-8
#: Finite-difference step (central differences: error ~ h^2).
FD_STEP = 1e-6


@dataclass(frozen=True)
class Check:
    """One check: what was compared, how far apart, against what tolerance."""

    function: str
    variant: str
    check: str
    max_abs_error: float
    max_rel_error: float
    tolerance: float
    passed: bool

    def as_dict(self) -> dict:
        """JSON-able, the keys of ``oscarm verify --json``'s checks."""
        return jsonable(self.__dict__)


def _compare(function, variant, check, actual, reference, tol) -> Check:
    actual, reference = np.asarray(actual, float), np.asarray(reference, float)
    if actual.shape != reference.shape:
        return Check(function, variant, check, float("inf"), float("inf"), tol, False)
    # Per state: the largest error, relative to max(1, the largest reference entry).
    abs_err = np.abs(actual - reference).reshape(len(actual), -1).max(axis=1)
    rel = abs_err / np.maximum(1.0, np.abs(reference).reshape(len(reference), -1).max(axis=1))
    return Check(function, variant, check, float(np.max(abs_err)), float(np.max(rel)), tol, bool(np.all(rel <= tol)))


class _Reference:
    """Numeric Pinocchio from the URDF as Pinocchio itself reads it (continuous joints: cos, sin)."""

    def __init__(self, description):
        import pinocchio as pin

        self.pin = pin
        model = pin.buildModelFromXML(description.urdf_xml, mimic=True)
        self.mimic = bool(description.structure.mimic)
        if self.mimic:
            self.all_joints = pin.buildModelFromXML(description.urdf_xml, mimic=False)
            self.all_joints.gravity.linear = (description.params.parameters[description.params.gravity_parameter].value
                                              * np.asarray(description.params.gravity_direction))
            self.all_data = self.all_joints.createData()
            self.S, self.c = description.structure.mimic_map()
        g = description.params.parameters[description.params.gravity_parameter].value
        model.gravity.linear = g * np.asarray(description.params.gravity_direction)
        self.model, self.data = model, model.createData()
        self.frame = frame_index(model, description.params.tip_frame)
        self.frame_name = description.params.tip_frame
        self.rows = list(description.task_rows)
        names = description.joint_names
        self.joint_q = [model.joints[model.getJointId(n)].idx_q for n in names]
        self.continuous = [model.joints[model.getJointId(n)].nq == 2 for n in names]
        nq = len(names)
        values = description.params.values()
        self.K, self.D = np.zeros((nq, nq)), np.zeros((nq, nq))
        for joint, name in description.params.springs.items():
            self.K[names.index(joint), names.index(joint)] = values[name]
        for joint, name in description.params.dampers.items():
            self.D[names.index(joint), names.index(joint)] = values[name]
        # URDF damping per joint; a mimic joint's acts on the joint it follows, scaled twice.
        follows = {description.structure.joint_names[i]: (description.structure.joint_names[j], k)
                   for i, j, k, _ in description.structure.mimic}
        for joint, damping in description.joint_damping.items():
            leader, scaling = follows.get(joint, (joint, 1.0))
            self.D[names.index(leader), names.index(leader)] += scaling**2 * damping

    def q(self, q: np.ndarray) -> np.ndarray:
        out = np.zeros(self.model.nq)
        for i, (at, two) in enumerate(zip(self.joint_q, self.continuous)):
            if two:
                out[at], out[at + 1] = np.cos(q[i]), np.sin(q[i])
            else:
                out[at] = q[i]
        return out

    def terms(self, q, v, a, tau) -> dict[str, np.ndarray]:
        pin, model, data = self.pin, self.model, self.data
        x = self.q(q)
        lwa = pin.LOCAL_WORLD_ALIGNED
        M = pin.crba(model, data, x)
        M = np.triu(M) + np.triu(M, 1).T
        nle = pin.nonLinearEffects(model, data, x, v)
        g = pin.computeGeneralizedGravity(model, data, x)
        C = pin.computeCoriolisMatrix(model, data, x, v)
        J = pin.computeFrameJacobian(model, data, x, self.frame, lwa)[self.rows]
        pin.computeJointJacobiansTimeVariation(model, data, x, v)
        Jdot = pin.getFrameJacobianTimeVariation(model, data, self.frame, lwa)[self.rows]
        pin.framesForwardKinematics(model, data, x)
        placement = data.oMf[self.frame].homogeneous.copy()
        if self.mimic:
            # Pinocchio's ABA and energies do not take mimic joints, and 4.1's Coriolis matrix and
            # frame Jacobian time variation of a mimic model are wrong (C v + g != nle; J-dot off
            # finite differences of J): those two come from the model with every joint a
            # coordinate, S' C_all(S q + c, S v) S and J-dot_all S, the others from M and the
            # centre of mass.
            T = 0.5 * v @ M @ v
            com = pin.centerOfMass(model, data, x)
            V = -float(data.mass[0]) * model.gravity.linear @ com
            accel = np.linalg.solve(M, tau - nle)
            x_all, v_all = self.S @ q + self.c, self.S @ v
            C = self.S.T @ pin.computeCoriolisMatrix(self.all_joints, self.all_data, x_all, v_all) @ self.S
            pin.computeJointJacobiansTimeVariation(self.all_joints, self.all_data, x_all, v_all)
            frame = frame_index(self.all_joints, self.frame_name)
            Jdot = pin.getFrameJacobianTimeVariation(self.all_joints, self.all_data, frame, lwa)[self.rows] @ self.S
        else:
            T = pin.computeKineticEnergy(model, data, x, v)
            V = pin.computePotentialEnergy(model, data, x)
            accel = pin.aba(model, data, x, v, tau)
        S = 0.5 * q @ self.K @ q
        return {"M": M, "nle": nle, "g": g, "C": C, "K": self.K, "D": self.D, "J": J, "Jdot": Jdot, "Jdotv": Jdot @ v,
                "tip": placement[[r for r in self.rows if r < 3], 3], "tip_placement": placement,
                "rnea": pin.rnea(model, data, x, v, a), "aba": accel, "energy": np.array([T, V, S, T + V + S])}


def random_states(description, n: int, seed: int):
    """Seeded states within the limits: q uniform in each joint's range ([-pi, pi] for an angle,
    [-0.5, 0.5] m for a position without limits), v, a and tau uniform in [-1, 1]."""
    model = description.pinocchio_model()
    lower, upper = model.lowerPositionLimit, model.upperPositionLimit
    kinds = description.structure.coordinate_types
    span = np.array([np.pi if k.startswith("R") else 0.5 for k in kinds])
    lo = np.where(np.isfinite(lower), lower, -span)
    hi = np.where(np.isfinite(upper), upper, span)
    rng = np.random.default_rng(seed)
    nq = description.nq
    return rng.uniform(lo, hi, (n, nq)), rng.uniform(-1, 1, (n, nq)), rng.uniform(-1, 1, (n, nq)), rng.uniform(-1, 1, (n, nq))


def _arguments(name: str, q, v, a, tau):
    return {"M": (q,), "nle": (q, v), "g": (q,), "C": (q, v), "K": (), "D": (), "J": (q,), "Jdot": (q, v), "Jdotv": (q, v),
            "tip": (q,), "tip_placement": (q,), "rnea": (q, v, a), "aba": (q, v, tau), "energy": (q, v),
            "terms": (q, v)}[name]


def _check_variant(compiled: CompiledModel, variant: str, reference: _Reference, states) -> list[Check]:
    Q, V, A, TAU = states
    out: list[Check] = []
    refs = [reference.terms(*s) for s in zip(Q, V, A, TAU)]
    # A solve's forward error grows with the condition of M (a gripper's fingers make it large):
    # ABA's tolerances are scaled by it.
    condition = max(1.0, max(np.linalg.cond(r["M"]) for r in refs))
    singles: dict[str, list] = {}
    for name, signature in compiled.signatures.items():
        values = [compiled.evaluate(name, *_arguments(name, q, v, a, tau)) for q, v, a, tau in zip(Q, V, A, TAU)]
        singles[name] = values
        if name == "terms":
            parts = ("M", "nle", "g", "C", "J", "Jdot", "tip")
            actual = [np.concatenate([np.ravel(x[p]) for p in parts]) for x in values]
            expected = [np.concatenate([np.ravel(r[p]) for p in parts]) for r in refs]
        elif name == "energy":
            actual = [np.array([x[k] for k in ("kinetic", "potential_gravity", "potential_spring", "total")]) for x in values]
            expected = [r["energy"] for r in refs]
        else:
            actual, expected = values, [r[name] for r in refs]
        scale = condition if name in ("aba",) else 1.0
        label = "against Pinocchio" + (f" (tolerance x cond(M) = {condition:.2g})" if scale > 1 else "")
        out.append(_compare(name, variant, label, np.array(actual), np.array(expected), PINOCCHIO_RTOL * scale))
        # The fast batch path (8 states per vector) against one state at a time.
        inputs = [np.ascontiguousarray(x) for x in _arguments(name, Q, V, A, TAU)]
        if inputs:
            batch = compiled.evaluate(name, *inputs)
            batch_flat = (np.concatenate([np.reshape(batch[k], (len(Q), -1)) for k in signature.output_names], axis=1)
                          if isinstance(batch, dict) else np.reshape(batch, (len(Q), -1)))
            single_flat = np.array([np.concatenate([np.ravel(x[k]) for k in signature.output_names]) if isinstance(x, dict)
                                    else np.ravel(x) for x in values])
            out.append(_compare(name, variant, "fast batch against single calls" + (" (x cond(M))" if scale > 1 else ""),
                                batch_flat, single_flat, BATCH_RTOL * scale))
    h = FD_STEP
    J = np.array(singles["J"])
    position = [i for i, r in enumerate(reference.rows) if r < 3]
    rotation = [(i, r - 3) for i, r in enumerate(reference.rows) if r >= 3]
    fd = []
    for q in Q:
        columns = []
        for i in range(len(q)):
            e = np.zeros(len(q))
            e[i] = h
            column = np.zeros(len(reference.rows))
            column[position] = (compiled.tip(q + e) - compiled.tip(q - e)) / (2 * h)
            if rotation:
                # An angular row: log(R(q + h e_i) R(q - h e_i)^T) / 2h, the angular velocity of
                # the tip frame in the world (LOCAL_WORLD_ALIGNED) per unit rate of coordinate i,
                # to O(h^2).
                ahead, behind = compiled.tip_placement(q + e)[:3, :3], compiled.tip_placement(q - e)[:3, :3]
                omega = Rotation.from_matrix(ahead @ behind.T).as_rotvec() / (2 * h)
                column[[k for k, _ in rotation]] = omega[[c for _, c in rotation]]
            columns.append(column)
        fd.append(np.array(columns).T)
    what = "tip" if not rotation else "tip and of its orientation"
    out.append(_compare("J", variant, f"against finite differences of {what}", J, np.array(fd), FD_RTOL))
    Jdot = np.array(singles["Jdot"])
    fd = np.array([(compiled.J(q + h * v) - compiled.J(q - h * v)) / (2 * h) for q, v in zip(Q, V)])
    out.append(_compare("Jdot", variant, "against finite differences of J along v", Jdot, fd, FD_RTOL))
    M = np.array(singles["M"])
    out.append(_compare("M", variant, "symmetric", M, np.transpose(M, (0, 2, 1)), PINOCCHIO_RTOL))
    smallest = np.array([np.linalg.eigvalsh(m)[0] for m in M])
    out.append(Check("M", variant, "positive definite (smallest eigenvalue > 0)", float(max(0.0, -smallest.min())),
                     float(max(0.0, -smallest.min())), 0.0, bool(np.all(smallest > 0))))
    Cv_g = np.array([c @ v + g for c, v, g in zip(singles["C"], V, singles["g"])])
    out.append(_compare("C", variant, "C v + g = nle", Cv_g, np.array(singles["nle"]), PINOCCHIO_RTOL))
    # Mdot - 2 C is skew-symmetric (Mdot by central differences along v).
    Mdot = np.array([(compiled.M(q + h * v) - compiled.M(q - h * v)) / (2 * h) for q, v in zip(Q, V)])
    N = Mdot - 2 * np.array(singles["C"])
    out.append(_compare("C", variant, "Mdot - 2 C skew-symmetric", N, -np.transpose(N, (0, 2, 1)), FD_RTOL))
    return out


def energy_balance(compiled: CompiledModel, variant: str, q0: np.ndarray, v0: np.ndarray) -> Check:
    """RK4 of the unforced, undamped plant M qdd + nle + K q = 0 from (q0, v0): the total energy
    (kinetic, gravity, spring) drifts at most :data:`ENERGY_RTOL` of the kinetic energy's swing."""
    K = compiled.K()
    M = compiled.M(q0)
    omega2 = np.linalg.eigvals(np.linalg.solve(M, K)).real
    omega_max = float(np.sqrt(max(omega2.max(), 0.0)))
    dt = ENERGY_DT_CYCLES / omega_max if omega_max > 0 else 1e-3
    steps = int(np.ceil(ENERGY_HORIZON / dt))
    dt = ENERGY_HORIZON / steps

    def accel(q, v):
        return compiled.aba(q, v, -K @ q)

    q, v = np.array(q0, float), np.array(v0, float)
    energies, kinetic = [], []
    for _ in range(steps + 1):
        e = compiled.energy(q, v)
        energies.append(e["total"])
        kinetic.append(e["kinetic"])
        k1q, k1v = v, accel(q, v)
        k2q, k2v = v + dt / 2 * k1v, accel(q + dt / 2 * k1q, v + dt / 2 * k1v)
        k3q, k3v = v + dt / 2 * k2v, accel(q + dt / 2 * k2q, v + dt / 2 * k2v)
        k4q, k4v = v + dt * k3v, accel(q + dt * k3q, v + dt * k3v)
        q, v = q + dt / 6 * (k1q + 2 * k2q + 2 * k3q + k4q), v + dt / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
    energies, kinetic = np.array(energies), np.array(kinetic)
    drift = float(np.max(np.abs(energies - energies[0])))
    swing = float(np.ptp(kinetic)) or 1.0
    return Check("energy", variant, f"unforced balance, {ENERGY_HORIZON:g} s of RK4, dt {dt:.2g} s (rel: of swing)",
                 drift, drift / swing, ENERGY_RTOL, drift <= ENERGY_RTOL * swing)


@dataclass(frozen=True)
class Verification:
    """Every check of one model, and whether all passed."""

    model: str
    checks: tuple[Check, ...]
    skipped: tuple[str, ...] = ()

    @property
    def passed(self) -> bool:
        """Whether every check passed."""
        return all(c.passed for c in self.checks)

    def as_dict(self) -> dict:
        """``{"model", "checks": [...], "skipped", "passed"}``, the JSON of ``oscarm verify``."""
        return {"model": self.model, "checks": [c.as_dict() for c in self.checks], "skipped": list(self.skipped),
                "passed": self.passed}


def verify(description, *, samples: int = 100, seed: int = 0, progress: Callable[[str], None] | None = None) -> Verification:
    """Check a model's generated code against numeric Pinocchio and the properties of dynamics.

    Parameters
    ----------
    description : oscarm.urdf.ModelDescription
        The model (:func:`oscarm.urdf.load_description`).
    samples : int
        Random states (seeded) within the joint limits.
    seed : int
        Seed of ``numpy.random.default_rng``.
    progress : callable, optional
        Called with a short message as each variant starts.

    Returns
    -------
    Verification
    """
    if not 1 <= samples <= MAX_SAMPLES:
        raise InvalidValue(f"--samples must be between 1 and {MAX_SAMPLES:,} (got {samples})")
    if seed < 0:
        raise InvalidValue(f"--seed must be >= 0 (got {seed})")
    say = progress or (lambda message: None)
    reference = _Reference(description)
    states = random_states(description, samples, seed)
    checks: list[Check] = []
    skipped = []
    for variant in ("baked", "parametric"):
        say(f"{variant} variant")
        try:
            compiled = load(generate(description, parametric=variant == "parametric"))
        except OscarmError as exc:
            if variant == "parametric":
                skipped.append(f"parametric variant: {exc}")
                continue
            raise
        if compiled.parametric:
            compiled.default_parameters = description.params.vector()
        checks += _check_variant(compiled, variant, reference, states)
        rng = np.random.default_rng(seed)
        checks.append(energy_balance(compiled, variant, states[0][0], rng.uniform(-0.5, 0.5, description.nq)))
    return Verification(description.params.name, tuple(checks), tuple(skipped))


def table(result: Verification) -> str:
    """The checks as a text table, one row each."""
    lines = [f"{'function':<14}{'variant':<11}{'check':<58}{'max abs':>11}{'max rel':>11}{'tol':>9}  ok"]
    for c in result.checks:
        lines.append(f"{c.function:<14}{c.variant:<11}{c.check[:57]:<58}{c.max_abs_error:11.2e}{c.max_rel_error:11.2e}"
                     f"{c.tolerance:9.0e}  {'yes' if c.passed else 'NO'}")
    for reason in result.skipped:
        lines.append(f"skipped: {reason}")
    lines.append(f"{sum(c.passed for c in result.checks)} of {len(result.checks)} checks passed")
    return "\n".join(lines)
