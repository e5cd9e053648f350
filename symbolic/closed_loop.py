"""The closed loop as two CasADi Functions: controller (Eqs. 18-20, 31) + plant + RK4.

``step(s, t, w, exc, gains, p_plant, p_ctrl, ref, cfg, T) -> (s_next, obs)`` does a sample's work and
the first RK4 sub-step of dt: it reports the sample at t and advances the loop to t + dt;
``substep(s, t, w, exc, gains, p_plant, p_ctrl, ref, cfg, T, tau) -> s_next`` does one further
sub-step of dt from t. The drivers call ``step`` once per sample and ``substep`` T / dt - 1
times after it (a run-time count, so one kernel serves every dt; with the default dt = T they
never call it). The plant is Pinocchio's model through the parametric functions at
``p_plant``; the controller is a *separate* computation with its own model (the same functions
at ``p_ctrl``: exact CCTC when p_ctrl = p_plant, ACCTC otherwise; or the paper's printed
terms), so the closed loop never collapses algebraically into xddot = J+ a.

Inputs (all column vectors; m task axes, nq joints, np parameters):

- ``s``: [q, v, eps, yf, (q_prev, v_prev if delayed)], eps = integral of the controller's error
  (Eq. 18: the integral, not the printed e-dot), yf = the ZN filter state;
- ``t``: time of the sample, s; ``w``: measurement noise [on q, on v] for this sample;
- ``exc``: the streamed base excitation at the sub-step's start, middle and end (each
  [force (nb), anchor (nb), anchor rate (nb)], :func:`oscarm.manifest.excitation_layout`;
  empty unless the experiment streams one: :mod:`oscarm.runtime.excitation`);
- ``gains``: [Kp (m), Kd (m), Ki (m)], or for ZN [ku (m), tu (m), N (m)];
- ``ref``: [H0 (m), step (m), move_time, circle_radius, circle_period, R0 (9, row by row; only
  with rotational task axes)]. On a rotational axis (rx, ry, rz) H is the component of
  log(R R0^T) (rad), H0 is 0, the reference rotation is R_d = Exp(phi_d) R0 and the error is the
  component of log(R_d R^T), not Hd - H; its rate is omega_d - J v, with the angular rows of the
  Jacobian (LOCAL_WORLD_ALIGNED);
- ``cfg``: see :data:`oscarm.manifest.CFG` (``dt`` there is the RK4 sub-step, s);
- ``T``: the sampling period, s (the integral eps_next = eps + T e and the ZN filter's
  discretisation use it; ``substep`` takes it only to share ``step``'s argument list);
- ``tau`` (``substep`` only): the actuator efforts held since the sample (sampled mode: the
  ``tau`` block of the sample's ``obs``, nq values, N or N m); continuous mode ignores it, its
  controller runs in every RK4 stage.

``obs`` is [H, Hd, e, tau, x_b - x_eq, bad, progress, outside]: the true tip (plant
kinematics) and error, the torque applied over [t, t + T) (sampled mode) or the controller's
output at t (continuous mode), the base displacement from static equilibrium (one per base
joint), a flag for a
state out of bounds, the step-response progress (H - H0)/step per axis and whether the error is
outside the 2 % band. Every one of these layouts is defined once, in :mod:`oscarm.manifest`:
the step is sliced with them, the C drivers get their offsets from them, the manifest records
them and the runtime reads them from there.

:func:`write_loop_sources` writes the whole kernel's C into a folder: the step and sub-step
emitted in structure-of-arrays layout for 8 lanes and for one (the fast and scalar paths), the
drivers over samples and designs (``templates/loop*.c``), the start-state functions the runtime
needs (:data:`START_FUNCTIONS`), so that the folder runs with nothing else present, and, when
asked for, CasADi's own step and sub-step (the reference path); as two compilation units
(:data:`LOOP_UNITS`).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from oscarm.coordinates import split_task_axes
from oscarm.errors import InvalidValue, OscarmError
from oscarm.experiment import Experiment, zn_settings
from oscarm.manifest import (
    CFG,
    DIVERGED_JOINT,
    DIVERGED_NAN,
    DIVERGED_NONE,
    EXCITATION_CHANNELS,
    LOOP_INPUTS,
    STREAMED_INPUTS,
    Layout,
    base_bound_code,
    loop_layouts,
    unit_part,
)
from oscarm.symbolic.codegen import render, write_sources
from oscarm.symbolic.derive import spd_solve
from oscarm.symbolic.soa import emit_soa


def reference(kind: str, t, H0, step, move_time, radius, period, plane: tuple[int, int] = (0, 1)):
    """Hd, dHd/dt, d2Hd/dt2 at time t (casadi expressions); ``plane``: the circle's two rows."""
    m = H0.size1()
    if kind == "step":
        return H0 + step, ca.SX.zeros(m), ca.SX.zeros(m)
    if kind == "quintic":
        tau = ca.fmin(ca.fmax(t / move_time, 0), 1)
        moving = ca.if_else(t < move_time, 1, 0)
        s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
        ds = moving * (30 * tau**2 - 60 * tau**3 + 30 * tau**4) / move_time
        dds = moving * (60 * tau - 180 * tau**2 + 120 * tau**3) / move_time**2
        return H0 + s * step, ds * step, dds * step
    if kind == "circle":
        a, b = plane
        if m < 2 or a == b:
            raise InvalidValue("the circle reference needs two task axes")
        w = 2 * np.pi / period
        c, sn = ca.cos(w * t), ca.sin(w * t)

        def rows(along_a, along_b):  # a vector in the circle's plane, 0 on the other axes
            return ca.vertcat(*(along_a if i == a else along_b if i == b else 0 for i in range(m)))

        centre = H0 - rows(radius, 0)
        return (centre + radius * rows(c, sn), radius * w * rows(-sn, c), -radius * w**2 * rows(c, sn))
    raise InvalidValue(f"unknown reference {kind!r}")


def skew(w):
    """[w]x, the 3x3 matrix of the cross product with the 3-vector w."""
    return ca.vertcat(ca.horzcat(0, -w[2], w[1]), ca.horzcat(w[2], 0, -w[0]), ca.horzcat(-w[1], w[0], 0))


def rotation_exp(phi):
    """Exp(phi): the rotation matrix of the rotation vector phi (Rodrigues' formula), accurate
    at phi = 0 ((1 - cos a)/a^2 written as 2 sin^2(a/2)/a^2; below an angle of 1e-100 rad both
    coefficients are their limits 1 and 1/2 to the last bit, and a^2 would underflow)."""
    angle = ca.norm_2(phi)
    safe = ca.fmax(angle, 1e-100)
    W = skew(phi)
    return ca.SX.eye(3) + ca.sin(safe) / safe * W + 2 * ca.sin(safe / 2) ** 2 / safe**2 * ca.mtimes(W, W)


def rotation_log(R):
    """log(R)v: the rotation vector of the rotation matrix R (the inverse of :func:`rotation_exp`).

    The angle is atan2(|w|, (tr R - 1)/2) with w = vee((R - R^T)/2) = sin(angle) n, accurate from
    0 to nearly pi; at pi exactly the axis is undefined (w = 0) and the result is 0. The loop
    takes it of the orientation error R_d R^T, which a tracking controller keeps far from pi.
    """
    w = 0.5 * ca.vertcat(R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1])
    sin_angle = ca.norm_2(w)
    angle = ca.atan2(sin_angle, (R[0, 0] + R[1, 1] + R[2, 2] - 1) / 2)
    return angle / ca.fmax(sin_angle, 1e-300) * w


def pseudo_inverse(kind: str, J, M, damping, threshold):
    """J+ of Eq. 13, damped least squares, or the dynamically consistent inverse."""
    m = J.size1()
    JJt = ca.mtimes(J, J.T)
    if kind == "pinv":
        return ca.mtimes(J.T, spd_solve(JJt, ca.DM.eye(m)))
    if kind == "dls":
        # sigma as Experiment.pseudo_inverse defines it: the smallest singular value of J from
        # the smallest eigenvalue of J J^T for one or two task rows (closed form); for more, the
        # geometric mean of the singular values, det(J J^T)^(1/2m) (>= sigma_min, no eigensolver).
        if m == 2:
            tr, det = JJt[0, 0] + JJt[1, 1], JJt[0, 0] * JJt[1, 1] - JJt[0, 1] * JJt[1, 0]
            lam_min = tr / 2 - ca.sqrt(ca.fmax(tr * tr / 4 - det, 0))
        else:
            lam_min = ca.det(JJt) ** (1.0 / m)
        sigma = ca.sqrt(ca.fmax(lam_min, 0))
        ratio = sigma / ca.fmax(threshold, 1e-300)
        lam2 = ca.if_else(sigma < threshold, damping**2 * (1 - ratio**2), 0)
        return ca.mtimes(J.T, spd_solve(JJt + lam2 * ca.SX.eye(m), ca.DM.eye(m)))
    if kind == "dynamic":
        Minv_Jt = spd_solve(M, J.T)
        return ca.mtimes(Minv_Jt, spd_solve(ca.mtimes(J, Minv_Jt), ca.DM.eye(m)))
    raise InvalidValue(f"unknown pseudo-inverse {kind!r}")


def base_coordinates(description) -> tuple[int, ...]:
    """The base joints' coordinates, in the parameter file's order."""
    return tuple(description.joint_names.index(name) for name in description.params.base_joints)


def passive_coordinates(description, experiment: Experiment) -> tuple[int, ...]:
    """The coordinates without an actuator: every base joint's with ``experiment.passive_base``,
    else those the parameter file's ``[base] actuated`` marks false."""
    bases, actuated = base_coordinates(description), description.params.base_actuated
    return bases if experiment.passive_base else tuple(b for b, a in zip(bases, actuated) if not a)


def passive_base_law(ctrl, q, v, J, a, passive: tuple[int, ...], experiment: Experiment, c: dict, f_known=(0, 0)):
    """The efforts of CCTC on a passive base (README, "A passive base"): tau (nq), 0 on ``passive``.

    With passive coordinates p and actuated a, h = nle + K q + D v (the spring and damper terms
    on the arm's rows only as ``cancel_spring``/``cancel_damper`` say), the passive rows
    M_pp qdd_p + M_pa qdd_a + h_p = 0 give the task acceleration
    Hdd = J* qdd_a + Jdot v - J_p M_pp^-1 h_p with J* = J_a - J_p M_pp^-1 M_pa. So
    qdd_a = J*+ (a + J_p M_pp^-1 h_p), where a = Hdd_d - Jdot v + u is Eq. 19's command, and
    tau_a = Mbar qdd_a + hbar_a with Mbar = M_aa - M_ap M_pp^-1 M_pa and
    hbar_a = h_a - M_ap M_pp^-1 h_p (collocated partial feedback linearisation, Spong 1994).
    Optional: null-space damping of the arm's self-motion, N* (-K_n v_a), and base damping
    q_dd_a += N* z, z = (M_pa N*)+ M_pp K_B v_p, with N* = I - J*+ J* (J*+ the exact
    pseudo-inverse where the task's is damped least squares, so that J* N* = 0); the
    pseudo-inverse of M_pa N* is damped by 1e-12 |M_pa|^2 so that it is 0, not a division by
    zero, where M_pa N* vanishes. ``f_known``: the streamed excitation's generalised force as
    the controller is told it (``excitation_feedforward``), (force + K x_a, D xdot_a),
    subtracted from h with the spring's and the damper's terms.
    """
    nq = q.size1()
    P, A = list(passive), [i for i in range(nq) if i not in passive]
    M = ctrl.M(q)
    Kq, Dv = ca.mtimes(ctrl.K(), q), ca.mtimes(ctrl.D(), v)
    keep_k = ca.DM([1.0 if (i in passive or experiment.cancel_spring) else 0.0 for i in range(nq)])
    keep_d = ca.DM([1.0 if (i in passive or experiment.cancel_damper) else 0.0 for i in range(nq)])
    h = ctrl.nle(q, v) + keep_k * (Kq - f_known[0]) + keep_d * (Dv - f_known[1])
    Mpp, Mpa, Map, Maa = M[P, P], M[P, A], M[A, P], M[A, A]
    X, y = spd_solve(Mpp, Mpa), spd_solve(Mpp, h[P])
    Jp = J[:, P]
    J_star = J[:, A] - ca.mtimes(Jp, X)
    M_bar, h_bar = Maa - ca.mtimes(Map, X), h[A] - ca.mtimes(Map, y)
    J_star_plus = pseudo_inverse(experiment.pseudo_inverse, J_star, M_bar, c["dls_damping"], c["dls_threshold"])
    qdd_a = ca.mtimes(J_star_plus, a + ca.mtimes(Jp, y))
    v_a, v_p = v[A], v[P]
    # The null space of J* from an exact inverse: the damped least-squares one is no generalised
    # inverse (J* J*+ != I), and its I - J*+ J* would leak the base damping into the task.
    exact = J_star_plus if experiment.pseudo_inverse != "dls" else pseudo_inverse("pinv", J_star, None, 0, 0)
    N_star = ca.SX.eye(len(A)) - ca.mtimes(exact, J_star)
    if experiment.null_space_gain > 0:
        qdd_a += -c["null_space_gain"] * ca.mtimes(N_star, v_a)
    if experiment.base_damping_gain > 0:
        R = ca.mtimes(Mpa, N_star)
        delta = 1e-12 * ca.sumsqr(Mpa) + 1e-300
        z = ca.mtimes(R.T, spd_solve(ca.mtimes(R, R.T) + delta * ca.SX.eye(len(P)),
                                    ca.mtimes(Mpp, c["base_damping_gain"] * v_p)))
        qdd_a += ca.mtimes(N_star, z)
    tau = ca.SX.zeros(nq)
    tau[A] = ca.mtimes(M_bar, qdd_a) + h_bar
    return tau


def kernel_layouts(description, experiment: Experiment, n_parameters: int) -> dict[str, Layout]:
    """The layouts of the kernel of ``experiment`` on ``description`` (:func:`oscarm.manifest.loop_layouts`)."""
    return loop_layouts(description.nq, len(description.task_rows), experiment.controller, experiment.delay,
                        n_parameters, len(description.params.base_joints),
                        bool(split_task_axes(description.params.task_axes)[1]),
                        experiment.structural_key()["disturbance"] == "streamed")


class _Model:
    """The terms one side of the loop (plant or controller) needs, as casadi calls."""

    def __init__(self, functions: dict, p):
        self.f, self.p = functions, p

    def has(self, name: str) -> bool:
        return name in self.__dict__["f"]

    def __getattr__(self, name):
        fn = self.__dict__["f"][name]
        p = self.__dict__["p"]
        if p is not None:
            return lambda *args: fn(*args, p)
        # A baked model: K() and D() take no input (calling a casadi Function with none would
        # return a dict of its outputs).
        return lambda *args: fn(*args) if args else fn.call([])[0]


def build_step(symbolic, experiment: Experiment, controller_functions: dict | None = None) -> ca.Function:
    """The closed-loop ``step`` Function alone (see :func:`build_loop` and the module docstring)."""
    return build_loop(symbolic, experiment, controller_functions)["step"]


def build_loop(symbolic, experiment: Experiment, controller_functions: dict | None = None) -> dict:
    """Build the closed-loop ``step`` and ``substep`` Functions (see the module docstring), and
    the staged kernel's parts.

    The number of sub-steps per sample, T / dt, is not compiled in: ``step`` holds the first
    RK4 sub-step, the drivers call ``substep`` for the others, so the code's size does not grow
    with it and one kernel serves every dt (T and dt are run-time inputs).

    Parameters
    ----------
    symbolic : oscarm.symbolic.SymbolicModel
        The plant, and the controller's model unless overridden. Parametric (the parameters a
        run-time input) or baked (compiled in; ``p_plant`` and ``p_ctrl`` are then empty).
    experiment : Experiment
        Its structural fields shape the code; numeric fields are run-time inputs.
    controller_functions : dict of str to casadi.Function, optional
        The controller's model (M, nle, K, D, J, Jdot, tip taking ``p``, and Jdotv if it has
        one: else Jdot v is formed), e.g. the paper's printed terms; defaults to
        ``symbolic.functions``.

    Returns
    -------
    dict
        ``"step"`` and ``"substep"`` (casadi.Function), and ``"stages"``: the staged kernel's
        parts by name (casadi.Function; ``templates/loop_staged.c`` composes them): ``"rhs"``
        (continuous mode: the state's derivative and the efforts at (s, t)), or ``"sample"``
        (the efforts, the next state's controller part and the plant's acceleration at the
        sample's state under them) and ``"accel"`` (the plant's acceleration under held
        efforts), and ``"observe"`` (``obs`` given the efforts).
    """
    description = symbolic.description
    nq, m, npar = description.nq, len(description.task_rows), len(symbolic.parameter_names)
    pmodel = description.pinocchio_model()
    lower, upper = pmodel.lowerPositionLimit, pmodel.upperPositionLimit
    bases = base_coordinates(description)
    excited = description.joint_names.index(description.params.base_excited)
    delayed = experiment.delay
    task_axes = tuple(description.params.task_axes)
    position, rotation = split_task_axes(task_axes)
    # The rotational axes' components of a rotation vector (rx -> 0, ry -> 1, rz -> 2).
    components = [description.task_rows[i] - 3 for i in rotation]
    experiment = experiment.resolve(task_axes, pmodel.effortLimit)
    plane = tuple(task_axes.index(a) for a in experiment.circle_axes) if experiment.circle_axes else (0, 1)
    streamed = experiment.structural_key()["disturbance"] == "streamed"
    layouts = kernel_layouts(description, experiment, npar)
    S, G, R, F = layouts["state"].slices(), layouts["gains"], layouts["ref"].slices(), layouts["cfg"].slices()

    s = ca.SX.sym("s", layouts["state"].size)
    t = ca.SX.sym("t")
    w = ca.SX.sym("w", layouts["w"].size)
    exc = ca.SX.sym("exc", layouts["exc"].size)
    gains = ca.SX.sym("gains", G.size)
    p_plant = ca.SX.sym("p_plant", npar)
    p_ctrl = ca.SX.sym("p_ctrl", npar)
    ref = ca.SX.sym("ref", layouts["ref"].size)
    cfg = ca.SX.sym("cfg", layouts["cfg"].size)
    T = ca.SX.sym("T")
    tau_held = ca.SX.sym("tau", nq)
    c = {name: cfg[F[name]] if F[name].stop - F[name].start > 1 else cfg[F[name].start] for name in CFG}
    H0, step_size = ref[R["H0"]], ref[R["step"]]
    move_time, radius, period = ref[R["move_time"].start], ref[R["circle_radius"].start], ref[R["circle_period"].start]
    R0 = ca.reshape(ref[R["R0"]], 3, 3).T if rotation else None  # stored row by row
    gain_1, gain_2, gain_3 = (gains[sl] for sl in G.slices().values())
    plant = _Model(symbolic.functions, p_plant if symbolic.parametric else None)
    ctrl = _Model(controller_functions or symbolic.functions, p_ctrl if symbolic.parametric else None)
    B = ca.DM.zeros(nq)  # where impulse and sine act: the excited base joint
    B[excited] = 1.0
    passive = passive_coordinates(description, experiment)

    def f_d(time):
        kind = experiment.disturbance
        if kind not in ("impulse", "sine"):  # none, or a streamed excitation (streamed_force)
            return 0
        if kind == "impulse":
            start = c["disturbance_time"]
            return ca.if_else(ca.logic_and(time >= start, time < start + c["impulse_width"]), c["disturbance_amplitude"], 0)
        return c["disturbance_amplitude"] * ca.sin(2 * np.pi * c["disturbance_frequency"] * time)

    def task(model, qx):
        """The task coordinates H (m) at qx and the tip's orientation R (None without rotational
        axes): positions, and on a rotational axis the rotation vector log(R R0^T)'s component."""
        H = ca.SX.zeros(m)
        if position:
            H[list(position)] = model.tip(qx)
        if not rotation:
            return H, None
        Rx = model.tip_placement(qx)[:3, :3]
        H[list(rotation)] = rotation_log(ca.mtimes(Rx, R0.T))[components]
        return H, Rx

    def task_error(Hd, H, Rx):
        """e = Hd - H on the position axes; on the rotational ones log(R_d R^T)'s component, with
        R_d = Exp(phi_d) R0 and phi_d the reference's rotation vector (0 on the axes not in the task)."""
        e = Hd - H
        if rotation:
            phi_d = ca.SX.zeros(3)
            phi_d[components] = Hd[list(rotation)]
            R_d = ca.mtimes(rotation_exp(phi_d), R0)
            e[list(rotation)] = rotation_log(ca.mtimes(R_d, Rx.T))[components]
        return e

    feedforward = experiment.excitation_feedforward

    def controller(qm, vm, eps, yf, time, stage="start"):
        """tau (nq), the controller's error e (m) and the filter derivative dyf (m); ``stage``:
        which of the sub-step's excitation values the controller is told (feed-forward)."""
        f_known = streamed_force(stage, ctrl) if feedforward else (0, 0)
        (H, Rm), J = task(ctrl, qm), ctrl.J(qm)
        # Jdot v as the tip's bias acceleration, without forming Jdot (a controller model given
        # as printed terms may have Jdot alone).
        Jdv = ctrl.Jdotv(qm, vm) if ctrl.has("Jdotv") else ca.mtimes(ctrl.Jdot(qm, vm), vm)
        Hd, dHd, ddHd = reference(experiment.reference, time, H0, step_size, move_time, radius, period, plane)
        e = task_error(Hd, H, Rm)
        Jv = ca.mtimes(J, vm)
        de = dHd - Jv
        if experiment.controller == "cctc":
            Kp, Kd, Ki = gain_1, gain_2, gain_3
            u = Kd * de + Kp * e + Ki * eps
            dyf = ca.SX.zeros(m)
        else:  # Ziegler-Nichols, Eq. 31: derivative on the measurement, filtered by 1/(1 + s Td/N)
            ku, tu, N = gain_1, gain_2, gain_3
            kc, Ti, Td = zn_settings(ku, tu)
            dyf = (H - yf) * N / Td
            u = kc * (e + eps / Ti - Td * dyf)
        a = ddHd - Jdv + u
        if passive:
            tau = passive_base_law(ctrl, qm, vm, J, a, passive, experiment, c, f_known)
        else:
            # M is needed for the dynamically consistent J+; otherwise M qdd + nle is one pass of
            # the recursive Newton-Euler algorithm (same value, without the joint-space inertia).
            M = ctrl.M(qm) if experiment.pseudo_inverse == "dynamic" or not ctrl.has("rnea") else None
            Jp = pseudo_inverse(experiment.pseudo_inverse, J, M, c["dls_damping"], c["dls_threshold"])
            qdd = ca.mtimes(Jp, a)
            if experiment.null_space_gain > 0:
                # (I - J+ J)(-K_n v), with J v shared with the error rate above; the projector from
                # an exact inverse (the damped least-squares one is none: J J+ != I).
                exact = Jp if experiment.pseudo_inverse != "dls" else pseudo_inverse("pinv", J, None, 0, 0)
                qdd += -c["null_space_gain"] * (vm - ca.mtimes(exact, Jv))
            tau = ctrl.rnea(qm, vm, qdd) if M is None else ca.mtimes(M, qdd) + ctrl.nle(qm, vm)
            if experiment.cancel_spring:  # the spring's whole pull, toward the anchor where it moves
                tau += ca.mtimes(ctrl.K(), qm) - f_known[0]
            if experiment.cancel_damper:
                tau += ca.mtimes(ctrl.D(), vm) - f_known[1]
        if experiment.structural_key()["saturated"]:
            limit = c["torque_limit"]  # one per actuator (inf where none)
            tau = ca.fmin(ca.fmax(tau, -limit), limit)
        return tau, e, dyf

    nb = len(bases)
    E = ca.DM.zeros(nq, nb)  # a base-joint vector into the coordinates
    for k, b in enumerate(bases):
        E[b, k] = 1.0
    X = layouts["exc"].slices()

    def streamed_force(stage: str, model):
        """The streamed excitation's generalised force at a sub-step's stage (start, middle,
        end), in two parts: the force channels plus K x_a, and D xdot_a (the spring's and the
        damper's pull toward the moving anchor: they act on x - x_a, xdot - xdot_a), with
        ``model``'s K and D."""
        if not streamed:
            return 0, 0
        values = exc[X[stage]]
        force, anchor, rate = (ca.mtimes(E, values[i * nb:(i + 1) * nb]) for i in range(len(EXCITATION_CHANNELS)))
        return force + ca.mtimes(model.K(), anchor), ca.mtimes(model.D(), rate)

    def accel(q, v, tau, time, stage):
        spring, damper = streamed_force(stage, plant)
        force = tau - ca.mtimes(plant.K(), q) - ca.mtimes(plant.D(), v) + B * f_d(time) + spring + damper
        return plant.aba(q, v, force)

    q, v = s[S["q"]], s[S["v"]]
    eps, yf = s[S["eps"]], s[S["yf"]]
    dt = c["dt"]

    def rk4_held(qk, vk, tau, t0):
        """One RK4 step of dt from t0 with the efforts tau held (sampled mode): (q, v) after it."""
        k1q, k1v = vk, accel(qk, vk, tau, t0, "start")
        k2q, k2v = vk + dt / 2 * k1v, accel(qk + dt / 2 * k1q, vk + dt / 2 * k1v, tau, t0 + dt / 2, "middle")
        k3q, k3v = vk + dt / 2 * k2v, accel(qk + dt / 2 * k2q, vk + dt / 2 * k2v, tau, t0 + dt / 2, "middle")
        k4q, k4v = vk + dt * k3v, accel(qk + dt * k3q, vk + dt * k3v, tau, t0 + dt, "end")
        return qk + dt / 6 * (k1q + 2 * k2q + 2 * k3q + k4q), vk + dt / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)

    def rhs(z, time, stage):
        """The continuous-mode state's derivative, and the efforts: the controller evaluated at z itself."""
        qz, vz = z[S["q"]], z[S["v"]]
        tau_z, e_z, dyf_z = controller(qz, vz, z[S["eps"]], z[S["yf"]], time, stage)
        return ca.vertcat(vz, accel(qz, vz, tau_z, time, stage), e_z, dyf_z), tau_z

    def rk4_continuous(z, t0):
        """One RK4 step of dt from t0 of the whole continuous-mode state."""
        k1 = rhs(z, t0, "start")[0]
        k2 = rhs(z + dt / 2 * k1, t0 + dt / 2, "middle")[0]
        k3 = rhs(z + dt / 2 * k2, t0 + dt / 2, "middle")[0]
        k4 = rhs(z + dt * k3, t0 + dt, "end")[0]
        return z + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

    def sample(advance: bool):
        """The sampled mode's once-per-sample work: the efforts held over [t, t + T), and the
        next state, its (q, v) moved by RK4 under them (``advance``) or left as they are (the
        staged kernel's C moves them)."""
        noisy = experiment.noise_std > 0
        W = layouts["w"].slices()
        qm_now = q + w[W["on_q"]] if noisy else q
        vm_now = v + w[W["on_v"]] if noisy else v
        if experiment.quantization > 0:
            quant = c["quantization"]
            qm_now = quant * ca.floor(qm_now / quant + 0.5)
        if delayed:
            qm, vm = s[S["q_prev"]], s[S["v_prev"]]
        else:
            qm, vm = qm_now, vm_now
        tau, e_ctrl, dyf = controller(qm, vm, eps, yf, t)
        qk, vk = rk4_held(q, v, tau, t) if advance else (q, v)
        # The controller's integral and filter advance by the whole period here: the further
        # sub-steps (substep) move the plant alone, under the same held efforts.
        eps_next = eps + T * e_ctrl
        if experiment.controller == "zn":
            # Exact discretisation of the first-order filter over one period.
            ZN_N, Td = gain_3, zn_settings(gain_1, gain_2)[2]
            H_meas = task(ctrl, qm)[0]
            yf_next = yf + (1 - ca.exp(-T * ZN_N / Td)) * (H_meas - yf)
        else:
            yf_next = yf
        parts = {"q": qk, "v": vk, "eps": eps_next, "yf": yf_next, "q_prev": qm_now, "v_prev": vm_now}
        return tau, ca.vertcat(*(parts[name] for name in layouts["state"].names))

    if experiment.mode == "sampled":
        tau_obs, s_next = sample(advance=True)
        q_sub, v_sub = rk4_held(q, v, tau_held, t)
        kept = {name: s[sl] for name, sl in S.items()}  # eps, yf and the delayed measurement stay
        s_sub = ca.vertcat(*(dict(kept, q=q_sub, v=v_sub)[name] for name in layouts["state"].names))
    else:
        s_next = rk4_continuous(s, t)
        tau_obs = controller(q, v, eps, yf, t)[0]
        s_sub = s_next  # every sub-step is the same RK4 step of the whole state

    H_true, R_true = task(plant, q)
    Hd, _, _ = reference(experiment.reference, t, H0, step_size, move_time, radius, period, plane)
    e_true = task_error(Hd, H_true, R_true)
    base_rel = q[list(bases)] - c["x_eq"]
    # Why the state is out of bounds (0: it is not): a base bound first (the first base joint's),
    # then a joint's limits (the first joint's).
    bad = ca.SX(DIVERGED_NONE)
    for i in reversed(range(nq)):  # the base too: beyond its URDF travel, whatever base_bound says
        if np.isfinite(lower[i]) and np.isfinite(upper[i]):
            bad = ca.if_else(ca.logic_or(q[i] < lower[i], q[i] > upper[i]), DIVERGED_JOINT + i, bad)
    for k in reversed(range(len(bases))):
        bad = ca.if_else(ca.fabs(base_rel[k]) > c["base_bound"][k], base_bound_code(nq, k), bad)
    has_step = ca.fabs(step_size) > 0
    safe_step = ca.if_else(has_step, step_size, 1)
    progress = ca.if_else(has_step, (H_true - H0) / safe_step, 0)
    outside = ca.if_else(ca.logic_and(has_step, ca.fabs(e_true) > 0.02 * ca.fabs(step_size)), 1, 0)
    parts = {"H": H_true, "Hd": Hd, "e": e_true, "tau": tau_obs, "base": base_rel,
             "bad": bad, "progress": progress, "outside": outside}
    inputs, names = [s, t, w, exc, gains, p_plant, p_ctrl, ref, cfg, T], ["s", "t", *LOOP_INPUTS, "T"]
    step = ca.Function("step", inputs, [s_next, ca.vertcat(*(parts[name] for name in layouts["obs"].names))],
                       names, ["s_next", "obs"])
    # The staged kernel's parts: the step's work once each, at the state s and
    # time t given, the stage's excitation at exc's "start" slice; templates/loop_staged.c
    # composes them into the step and sub-step. The observations take the efforts as an input.
    observed = dict(parts, tau=tau_held)
    stages = {"observe": ca.Function("observe", [*inputs, tau_held],
                                     [ca.vertcat(*(observed[name] for name in layouts["obs"].names))],
                                     [*names, "tau"], ["obs"])}
    if experiment.mode == "sampled":
        tau_s, s_ctrl = sample(advance=False)
        # The plant's first stage is at the sampled state itself: computed here, it shares the
        # controller's kinematics (its sines and cosines at least) as in the expanded step.
        stages["sample"] = ca.Function("sample", inputs, [s_ctrl, tau_s, accel(q, v, tau_s, t, "start")], names,
                                       ["s_next", "tau", "vdot"])
        stages["accel"] = ca.Function("accel", [*inputs, tau_held], [accel(q, v, tau_held, t, "start")],
                                      [*names, "tau"], ["vdot"])
    else:
        ds, tau_s = rhs(s, t, "start")
        stages["rhs"] = ca.Function("rhs", inputs, [ds, tau_s], names, ["sdot", "tau"])
    if experiment.mode == "continuous":
        # Every sub-step is the step itself (the controller in each RK4 stage), its observations
        # unused: a call of step, not a second copy of its code (which doubled a kernel's C and
        # its build time). loop_drivers emits the vector versions as calls too.
        args = [ca.MX.sym(name, step.size1_in(k)) for k, name in enumerate(names)] + [ca.MX.sym("tau", nq)]
        substep = ca.Function("substep", args, [step(*args[:-1])[0]], [*names, "tau"], ["s_next"])
    else:
        substep = ca.Function("substep", [*inputs, tau_held], [s_sub], [*names, "tau"], ["s_next"])
    return {"step": step, "substep": substep, "stages": stages}


#: Lanes of the vectorised driver: 8 doubles fill an AVX-512 register.
SIMD_WIDTH = 8
#: Inputs of ``step`` and ``substep`` that stay fixed over a design's samples (gains, p_plant,
#: p_ctrl, ref, cfg, T; not the streamed w and exc): the fast and scalar paths compute what depends on them alone once per
#: design, for each of the two.
INVARIANT_INPUTS = tuple(range(2 + STREAMED_INPUTS, 3 + len(LOOP_INPUTS)))
#: The dynamics a kernel folder carries besides its step, parametric like it: what the runtime
#: needs to put the plant at static equilibrium (K, g), the reference at the tip (tip, and
#: tip_placement for the start orientation R0 of rotational task axes) and to
#: choose a regular start pose (J, and M for the coupling Jacobian J* of a passive base), and
#: D, which with M and K bounds the RK4 step the plant allows (oscarm.stability.rk4_stable_dt).
START_FUNCTIONS = ("K", "D", "g", "tip", "tip_placement", "J", "M")
#: The C entry points of the three paths, by path name.
DRIVERS = {"reference": "oscarm_simulate", "fast": "oscarm_simulate_fast", "scalar": "oscarm_simulate_scalar"}


#: The compilation units of a closed-loop kernel's source (compiled in parallel,
#: :func:`oscarm.runtime.build.compile_library`): unit 0 holds CasADi's code (the start-state
#: functions have no emitted version), the reference driver and the one-lane step; unit 1 the
#: SIMD_WIDTH-lane step and the drivers. Fixed, so the library's code does not depend on the building machine.
LOOP_UNITS = 2


def loop_drivers(step: ca.Function, substep: ca.Function, layouts: dict[str, Layout], *,
                 reference_path: bool = False, stages: dict[str, ca.Function] | None = None,
                 ) -> tuple[str, dict[str, dict[int, int]]]:
    """C of the drivers (fast, scalar and, if asked for, reference) and the emitted step and sub-step.

    Parameters
    ----------
    step, substep : casadi.Function
        The loop's Functions (:func:`build_loop`).
    layouts : dict of str to Layout
        The kernel's layouts (:func:`oscarm.manifest.loop_layouts`).
    reference_path : bool, default False
        Include the reference driver, which runs CasADi's generated step (the caller has
        CasADi generate it).
    stages : dict of str to casadi.Function, optional
        The staged kernel's parts (:func:`build_loop`'s ``"stages"``): the step and sub-step are
        then their RK4 composition (``templates/loop_staged.c``), not ``step`` and ``substep``
        emitted whole (the expanded kernel, the default).

    Returns
    -------
    (str, dict)
        The C, its parts guarded by compilation unit (:data:`LOOP_UNITS`), and the hoisted
        values per lane of each emitted Function by name (``"step"``, ``"substep"``) and lane
        width.
    """
    sizes = [layouts[name].size for name in LOOP_INPUTS]
    nq = layouts["state"]["q"].stop
    expected = [layouts["state"].size, 1, *sizes, 1]  # s, t, the loop inputs, T
    for fn, want in ((step, expected), (substep, [*expected, nq])):  # the sub-step's held tau last
        if [fn.size1_in(k) for k in range(fn.n_in())] != want or fn.size1_out(0) != layouts["state"].size:
            raise OscarmError(f"the closed-loop {fn.name()}'s inputs do not match their layouts")
    stage = layouts["exc"].size // 3  # one stage time's channels (0: no stream)
    defines = [f"#define OSC_NSTREAM {STREAMED_INPUTS}", f"#define OSC_IN_EXC {LOOP_INPUTS.index('exc')}",
               f"#define OSC_EXC_SUB {2 * stage}",
               f"#define OSC_NS {layouts['state'].size}", f"#define OSC_NOBS {layouts['obs'].size}",
               f"#define OSC_NMET {layouts['metrics'].size}", f"#define OSC_DIVERGED_NAN {DIVERGED_NAN}"]
    for layout, prefix in (("obs", "OSC_OBS"), ("metrics", "OSC_MET")):
        defines += [f"#define {prefix}_{block.upper()} {sl.start}" for block, sl in layouts[layout].slices().items()]
    m = layouts["obs"]["H"].stop
    nb = layouts["obs"]["base"].stop - layouts["obs"]["base"].start
    # Every unit starts with the emitted code's math (a second copy is skipped when the file
    # compiles whole) and the layouts, types and helpers of loop.c.
    code = render("unit_prelude.h") + render("vector_math.h") + render(
        "loop.c", LAYOUTS="\n".join(defines), M=m, NQ=nq, NB=nb, NIN=len(LOOP_INPUTS),
        INNAMES=", ".join(LOOP_INPUTS), INSIZES=", ".join(map(str, sizes)), W=SIMD_WIDTH)
    if reference_path:
        code += unit_part(render("loop_reference.c"), 0)
    hoisted: dict[str, dict[int, int]] = {"step": {}, "substep": {}}
    continuous = substep.is_a("MXFunction")  # the sub-step is the step itself (see build_loop)
    for unit, width in enumerate((1, SIMD_WIDTH)):
        if stages is None:
            emitted = emit_soa(step, f"oscarm_loop_soa{width}", width, INVARIANT_INPUTS)
            source, n_step = emitted.source, emitted.n_invariant
            if continuous:
                n_sub = n_step
            else:
                sub = emit_soa(substep, f"oscarm_loop_substep_soa{width}", width, INVARIANT_INPUTS)
                source, n_sub = source + sub.source, sub.n_invariant
        else:
            source, n_step, n_sub = _staged_step(stages, layouts, width, continuous)
        if continuous:
            source += render("loop_substep_is_step.c", W=width)
        hoisted["step"][width], hoisted["substep"][width] = n_step, n_sub
        block = render("loop_block.c", W=width, MAXIN=max(sizes), NINV=n_step, NINVSUB=n_sub)
        code += unit_part(source + block + (render("loop_drivers.c", W=SIMD_WIDTH) if unit else ""), unit)
    return code, hoisted


def _staged_step(stages: dict[str, ca.Function], layouts: dict[str, Layout], width: int,
                 continuous: bool) -> tuple[str, int, int]:
    """The staged kernel's step and sub-step at one lane width: the C, and the hoisted values
    per lane of each (the step's parts side by side in its array, in the template's order)."""
    order = ("rhs", "observe") if continuous else ("sample", "observe", "accel")
    emitted = {name: emit_soa(stages[name], f"osc_stage_{name}{width}", width, INVARIANT_INPUTS) for name in order}
    offsets, total = {}, 0
    for name in order:
        offsets[name], total = total, total + emitted[name].n_invariant
    stage = layouts["exc"].size // 3  # one stage time's channels, start, middle, end (0: no stream)
    state = layouts["state"].slices()
    source = "".join(emitted[name].source for name in order) + render(
        "loop_staged.c", W=width, SAMPLED=int(not continuous), IN_CFG=2 + LOOP_INPUTS.index("cfg"),
        IN_EXC=2 + LOOP_INPUTS.index("exc"), DT=layouts["cfg"]["dt"].start,
        EXC_MIDDLE=stage, EXC_END=2 * stage,
        Q0=state["q"].start, V0=state["v"].start, C_OBSERVE=offsets["observe"], C_ACCEL=offsets.get("accel", 0))
    return source, total, (total if continuous else emitted["accel"].n_invariant)


def write_loop_sources(symbolic, experiment: Experiment, folder, *, reference_path: bool = False) -> dict:
    """Write a closed-loop kernel's C and serialized Functions into ``folder``.

    Parameters
    ----------
    symbolic : oscarm.symbolic.SymbolicModel
        The parametric model (the plant, and the controller's model unless the experiment uses
        the paper's printed terms).
    experiment : Experiment
        Its structural fields (:meth:`Experiment.structural_key`) shape the code.
    folder : Path
        Where the sources go.
    reference_path : bool, default False
        Also have CasADi generate the step and sub-step, and the driver that runs them
        (``path="reference"``): the emitted code's independent check, which roughly doubles a
        real arm's source and its build.

    Returns
    -------
    dict
        The manifest's ``functions`` (the start-state dynamics, callable from Python) and
        ``closed_loop`` (structure, layouts, drivers, hoisted values) entries.
    """
    controller_functions = None
    if experiment.estimate != "model":
        if not symbolic.parametric:
            raise InvalidValue("the paper's printed model is an estimate for the parametric kernel of the default model")
        from oscarm.symbolic.paper_estimate import paper_functions

        controller_functions = paper_functions(symbolic, corrected=experiment.estimate == "paper-corrected")
    elif not symbolic.parametric and any(f != 1.0 for f in experiment.model_error.values()):
        # ACCTC on a baked kernel: the controller's model is a second baked derivation with the
        # parameters scaled by the model error (the plant keeps the true ones).
        from oscarm.symbolic.derive import derive
        from oscarm.urdf.description import describe

        values = symbolic.description.params.values()
        scaled = {name: values[name] * factor for name, factor in experiment.model_error.items()}
        controller_functions = derive(describe(symbolic.description.params.with_values(scaled))).functions
    loop = build_loop(symbolic, experiment, controller_functions)
    stages = loop.pop("stages")
    step = loop["step"]
    description = symbolic.description
    experiment = experiment.resolve(description.params.task_axes, description.pinocchio_model().effortLimit)
    layouts = kernel_layouts(description, experiment, len(symbolic.parameter_names))
    drivers, hoisted = loop_drivers(step, loop["substep"], layouts, reference_path=reference_path,
                                    stages=stages if experiment.kernel == "staged" else None)
    functions = {**loop, **{name: symbolic.functions[name] for name in START_FUNCTIONS}}
    table = write_sources(functions, folder, batch=START_FUNCTIONS, casadi=[*START_FUNCTIONS, *(loop if reference_path else ())],
                          emitted=(), extra_c=drivers, units=LOOP_UNITS)
    pmodel = description.pinocchio_model()

    def finite(x):  # JSON has no infinity: a missing limit is None
        return float(x) if np.isfinite(x) else None

    return {
        "functions": table,
        "closed_loop": {
            "structure": experiment.structural_key(),
            # A baked kernel compiles its controller's model error in; a parametric one takes it.
            "model_error": dict(experiment.model_error) if not symbolic.parametric else None,
            "base_joints": list(description.params.base_joints),
            "base_excited": description.params.base_excited,
            # What a sea needs to know of the base (oscarm.runtime.excitation.BaseGeometry).
            "base_axes": [[float(x) for x in axis] for axis in description.base_axes()],
            "gravity_direction": [float(x) for x in description.params.gravity_direction],
            "gravity_parameter": description.params.gravity_parameter,
            "rao": {joint: {k: list(v) for k, v in table.items()} for joint, table in description.params.rao.items()},
            "passive_joints": [description.joint_names[i] for i in passive_coordinates(description, experiment)],
            # Position limits per coordinate (None: none) and the parameter file's start pose.
            "limits": {"lower": [finite(x) for x in pmodel.lowerPositionLimit],
                       "upper": [finite(x) for x in pmodel.upperPositionLimit]},
            "initial": dict(description.params.initial),
            # The URDF effort limit per coordinate (None: none), for torque_limit = "urdf".
            "effort": [finite(x) if x > 0 else None for x in pmodel.effortLimit],
            "layouts": {name: layout.to_json() for name, layout in layouts.items()},
            "inputs": list(LOOP_INPUTS),
            "drivers": {path: symbol for path, symbol in DRIVERS.items() if reference_path or path != "reference"},
            "simd_width": SIMD_WIDTH,
            "hoisted_per_lane": {str(width): n for width, n in hoisted["step"].items()},
            "step_instructions": int(step.n_instructions()),
            # The sub-steps after a sample's first (T / dt - 1 of them, a run-time count).
            "substep_hoisted_per_lane": {str(width): n for width, n in hoisted["substep"].items()},
            "substep_instructions": int(loop["substep"].n_instructions()),
        },
    }
