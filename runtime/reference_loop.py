"""The closed loop written plainly in Python: the readable reference for the compiled kernel.

Each RK4 stage calls the compiled dynamics (:class:`~oscarm.runtime.CompiledModel`, either
variant) and computes Eq. 19 with numpy. It is slow (tens of microseconds a step) and exists to
be read and to check the generated loop against (tests/test_closed_loop.py). It covers the
controllers, modes, references, disturbances (the streamed ones too), pseudo-inverses,
rotational task axes, the passive base and the measurement realism (noise, quantisation,
one-sample delay, torque limits) of :class:`~oscarm.experiment.Experiment`.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from oscarm.coordinates import ROTATION_AXES, split_task_axes
from oscarm.errors import InvalidValue
from oscarm.experiment import Experiment, zn_settings


def reference_signal(experiment: Experiment, t: float, H0: np.ndarray, plane: tuple[int, int] = (0, 1)):
    """Hd, dHd/dt and d2Hd/dt2 at time t (``experiment`` resolved; ``plane``: the circle's rows)."""
    step = np.asarray(experiment.step, dtype=float)
    if experiment.reference == "step":
        return H0 + step, np.zeros_like(H0), np.zeros_like(H0)
    if experiment.reference == "quintic":
        Tm = experiment.move_time
        tau = min(max(t / Tm, 0.0), 1.0)
        moving = 1.0 if t < Tm else 0.0
        s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
        ds = moving * (30 * tau**2 - 60 * tau**3 + 30 * tau**4) / Tm
        dds = moving * (60 * tau - 180 * tau**2 + 120 * tau**3) / Tm**2
        return H0 + s * step, ds * step, dds * step
    r, w = experiment.circle_radius, 2 * math.pi / experiment.circle_period
    c, s = math.cos(w * t), math.sin(w * t)
    ea, eb = np.zeros_like(H0), np.zeros_like(H0)
    ea[plane[0]], eb[plane[1]] = 1.0, 1.0
    return H0 - r * ea + r * (c * ea + s * eb), r * w * (-s * ea + c * eb), -r * w * w * (c * ea + s * eb)


def base_force(experiment: Experiment, t: float) -> float:
    """f_d(t) of Eq. 1, N."""
    if experiment.disturbance == "impulse":
        t0 = experiment.disturbance_time
        return experiment.disturbance_amplitude if t0 <= t < t0 + experiment.impulse_width else 0.0
    if experiment.disturbance == "sine":
        return experiment.disturbance_amplitude * math.sin(2 * math.pi * experiment.disturbance_frequency * t)
    return 0.0


class Task:
    """The task coordinates of a model's task axes, measured as the kernel does, with SciPy's
    rotations (an implementation of Exp and log independent of the kernel's).

    A position axis' coordinate is the tip's position; a rotational axis' is the component of
    the rotation vector log(R R0^T), R0 the tip's start orientation; its error is the component
    of log(R_d R^T), R_d = Exp(phi_d) R0, phi_d the reference's rotation vector.
    """

    def __init__(self, task_axes, R0: np.ndarray | None):
        self.position, self.rotation = split_task_axes(task_axes)
        if self.rotation and R0 is None:
            raise InvalidValue("rotational task axes are measured from the start orientation R0: pass it")
        self.components = [ROTATION_AXES.index(task_axes[i]) for i in self.rotation]
        self.R0, self.m = R0, len(task_axes)

    def coordinates(self, model, q, p):
        """H (m,) and the tip's orientation R (3, 3; None without rotational axes)."""
        H = np.zeros(self.m)
        if self.position:
            H[list(self.position)] = model.tip(q, p=p)
        if not self.rotation:
            return H, None
        R = model.tip_placement(q, p=p)[:3, :3]
        H[list(self.rotation)] = Rotation.from_matrix(R @ self.R0.T).as_rotvec()[self.components]
        return H, R

    def error(self, Hd, H, R):
        """e (m,): Hd - H on the position axes, log(R_d R^T) on the rotational ones."""
        e = Hd - H
        if self.rotation:
            phi_d = np.zeros(3)
            phi_d[self.components] = Hd[list(self.rotation)]
            R_d = Rotation.from_rotvec(phi_d).as_matrix() @ self.R0
            e[list(self.rotation)] = Rotation.from_matrix(R_d @ R.T).as_rotvec()[self.components]
        return e


def pseudo_inverse(experiment: Experiment, J: np.ndarray, M: np.ndarray) -> np.ndarray:
    """J+ (Eq. 13), damped least squares, or the dynamically consistent inverse."""
    JJt = J @ J.T
    if experiment.pseudo_inverse == "pinv":
        return J.T @ np.linalg.inv(JJt)
    if experiment.pseudo_inverse == "dls":
        # sigma as Experiment.pseudo_inverse defines it: sigma_min(J) for up to two task rows,
        # the geometric mean of J's singular values for more.
        lam = np.linalg.eigvalsh(JJt)[0] if len(JJt) <= 2 else np.linalg.det(JJt) ** (1.0 / len(JJt))
        sigma = math.sqrt(max(lam, 0.0))
        eps = experiment.dls_threshold
        lam2 = experiment.dls_damping**2 * (1 - (sigma / eps) ** 2) if sigma < eps else 0.0
        return J.T @ np.linalg.inv(JJt + lam2 * np.eye(len(JJt)))
    Minv_Jt = np.linalg.solve(M, J.T)
    return Minv_Jt @ np.linalg.inv(J @ Minv_Jt)


def passive_base_efforts(experiment, model, p_ctrl, J, a, q, v, passive, f_known=(0.0, 0.0)) -> np.ndarray:
    """CCTC on a passive base (README, "A passive base"): tau with 0 on the ``passive`` coordinates.

    J* = J_a - J_p M_pp^-1 M_pa; qdd_a = J*+ (a + J_p M_pp^-1 h_p); tau_a = Mbar qdd_a + hbar_a,
    Mbar = M_aa - M_ap M_pp^-1 M_pa, hbar_a = h_a - M_ap M_pp^-1 h_p, h = nle + K q + D v (K q,
    D v on the arm's rows only as cancel_spring, cancel_damper say); the optional null-space
    and base damping as :attr:`Experiment.null_space_gain`, :attr:`Experiment.base_damping_gain`;
    ``f_known`` the excitation's force the controller is told, (force + K x_a, D xdot_a),
    subtracted with K q and D v.
    """
    nq = len(q)
    P = list(passive)
    A = [i for i in range(nq) if i not in passive]
    M = model.M(q, p=p_ctrl)
    arm_k = 1.0 if experiment.cancel_spring else 0.0
    arm_d = 1.0 if experiment.cancel_damper else 0.0
    keep_k = np.array([1.0 if i in passive else arm_k for i in range(nq)])
    keep_d = np.array([1.0 if i in passive else arm_d for i in range(nq)])
    h = (model.nle(q, v, p=p_ctrl) + keep_k * (model.K(p=p_ctrl) @ q - f_known[0])
         + keep_d * (model.D(p=p_ctrl) @ v - f_known[1]))
    Mpp, Mpa, Map, Maa = M[np.ix_(P, P)], M[np.ix_(P, A)], M[np.ix_(A, P)], M[np.ix_(A, A)]
    X, y = np.linalg.solve(Mpp, Mpa), np.linalg.solve(Mpp, h[P])
    J_star = J[:, A] - J[:, P] @ X
    M_bar, h_bar = Maa - Map @ X, h[A] - Map @ y
    J_star_plus = pseudo_inverse(experiment, J_star, M_bar)
    qdd_a = J_star_plus @ (a + J[:, P] @ y)
    # From an exact inverse: the damped least-squares one would leak the base damping into the task.
    exact = J_star_plus if experiment.pseudo_inverse != "dls" else J_star.T @ np.linalg.inv(J_star @ J_star.T)
    N_star = np.eye(len(A)) - exact @ J_star
    qdd_a = qdd_a + N_star @ (-experiment.null_space_gain * v[A])
    if experiment.base_damping_gain > 0:
        R = Mpa @ N_star
        delta = 1e-12 * np.sum(Mpa**2) + 1e-300
        qdd_a = qdd_a + N_star @ (R.T @ np.linalg.solve(R @ R.T + delta * np.eye(len(P)),
                                                        Mpp @ (experiment.base_damping_gain * v[P])))
    tau = np.zeros(nq)
    tau[A] = M_bar @ qdd_a + h_bar
    return tau


def controller(experiment, model, p_ctrl, gains, q, v, eps, yf, t, H0, plane=(0, 1), *, passive,
               task: Task | None = None, f_known=(0.0, 0.0)):
    """Eq. 19 (or the ZN outer loop of Eq. 31): returns tau, the controller's e, dyf/dt.

    ``passive``: the coordinates without an actuator (empty: every coordinate is actuated, as on
    the paper's base); ``task``: how the task coordinates are measured (needed with rotational
    axes; default: the model's position axes); ``f_known``: the excitation's generalised force
    the controller is told (``excitation_feedforward``)."""
    m = len(H0)
    task = task if task is not None else Task(model.manifest["task_axes"], None)
    (H, R), J, Jdot = task.coordinates(model, q, p_ctrl), model.J(q, p=p_ctrl), model.Jdot(q, v, p=p_ctrl)
    Hd, dHd, ddHd = reference_signal(experiment, t, H0, plane)
    e = task.error(Hd, H, R)
    de = dHd - J @ v
    if experiment.controller == "cctc":
        Kp, Kd, Ki = gains[:m], gains[m:2 * m], gains[2 * m:]
        u = Kd * de + Kp * e + Ki * eps
        dyf = np.zeros(m)
    else:
        ku, tu, N = gains[:m], gains[m:2 * m], gains[2 * m:]
        kc, Ti, Td = zn_settings(ku, tu)
        dyf = (H - yf) * N / Td
        u = kc * (e + eps / Ti - Td * dyf)
    a = ddHd - Jdot @ v + u
    if passive:
        tau = passive_base_efforts(experiment, model, p_ctrl, J, a, q, v, passive, f_known)
    else:
        M = model.M(q, p=p_ctrl)
        Jp = pseudo_inverse(experiment, J, M)
        exact = Jp if experiment.pseudo_inverse != "dls" else J.T @ np.linalg.inv(J @ J.T)  # a projector: J exact = I
        qdd = Jp @ a + (np.eye(len(q)) - exact @ J) @ (-experiment.null_space_gain * v)
        tau = M @ qdd + model.nle(q, v, p=p_ctrl)
        if experiment.cancel_spring:
            tau = tau + model.K(p=p_ctrl) @ q - f_known[0]
        if experiment.cancel_damper:
            tau = tau + model.D(p=p_ctrl) @ v - f_known[1]
    limit = np.asarray(experiment.torque_limit, dtype=float)
    return np.clip(tau, -limit, limit), e, dyf


def measure(experiment: Experiment, q: np.ndarray, v: np.ndarray, noise_k: np.ndarray | None):
    """What the controller's sensors report at one sample: noise on q and v, then q quantised."""
    nq = len(q)
    qm, vm = q, v
    if experiment.noise_std > 0:
        qm, vm = q + noise_k[:nq], v + noise_k[nq:]
    if experiment.quantization > 0:
        step = experiment.quantization
        qm = step * np.floor(qm / step + 0.5)
    return qm, vm


def simulate_reference(experiment: Experiment, gains: np.ndarray, model, p_plant, p_ctrl, s0, H0, x_eq, base,
                       noise: np.ndarray | None = None, *, passive=None, excited: int | None = None, excitation=None):
    """Run one design; returns (states (N+1, ns), obs dict of arrays over the N+1 samples).

    ``model`` is the model's CompiledModel, parametric (``p_plant`` and ``p_ctrl`` its parameter
    vectors) or baked (both None: the parameters are compiled in); ``gains`` the kernel's gain
    vector; ``s0`` the initial [q, v, eps, yf] (and, with ``experiment.delay``, the measurement held from before
    the start, [q_prev, v_prev]); ``noise``, shape (N+1, 2 nq), the sensor noise on [q, v] at
    each sample, needed when ``experiment.noise_std > 0``; ``base`` the base coordinate (or
    coordinates) and ``x_eq`` its equilibrium; ``passive`` the coordinates without an actuator
    (default: the base's with ``experiment.passive_base``, else none); ``excited`` the
    coordinate impulse and sine act on (default the first base coordinate); ``excitation`` the
    streamed one (an :class:`~oscarm.runtime.excitation.Excitation`, evaluated at each RK4
    stage's own time: force on the base joints and the pull K x_a + D xdot_a of the moving anchor).
    """
    realism = experiment.quantization or experiment.noise_std or experiment.delay
    if realism and experiment.mode != "sampled":
        raise InvalidValue("measurement realism needs mode = 'sampled'")
    if experiment.noise_std > 0 and (noise is None or noise.shape != (experiment.n_samples + 1, 2 * model.nq)):
        raise InvalidValue("noise_std > 0 needs the noise draws, shape (n_samples + 1, 2 nq)")
    nq, m = model.nq, len(H0)
    task_axes = tuple(model.manifest["task_axes"])
    experiment = experiment.resolve(task_axes)
    plane = tuple(task_axes.index(a) for a in experiment.circle_axes) if experiment.circle_axes else (0, 1)
    B = np.zeros(nq)
    bases = [int(base)] if np.ndim(base) == 0 else [int(b) for b in base]
    passive = tuple(bases if experiment.passive_base else ()) if passive is None else tuple(passive)
    B[bases[0] if excited is None else excited] = 1.0
    K, D = model.K(p=p_plant), model.D(p=p_plant)
    rotational = split_task_axes(task_axes)[1]
    task = Task(task_axes, model.tip_placement(np.asarray(s0[:nq], float), p=p_plant)[:3, :3] if rotational else None)

    def streamed(t, K=K, D=D):
        """The excitation's generalised force at t: (force + K x_a, D xdot_a)."""
        if excitation is None:
            return 0.0, 0.0
        force, anchor, rate = np.split(excitation.at(t), 3)
        out, x_a, v_a = np.zeros(nq), np.zeros(nq), np.zeros(nq)
        out[bases], x_a[bases], v_a[bases] = force, anchor, rate
        return out + K @ x_a, D @ v_a

    def accel(q, v, tau, t):
        return model.aba(q, v, tau - K @ q - D @ v + B * base_force(experiment, t) + sum(streamed(t)), p=p_plant)

    K_ctrl, D_ctrl = model.K(p=p_ctrl), model.D(p=p_ctrl)

    def known(t):
        """What the controller is told of the excitation at t (its own K and D)."""
        return streamed(t, K_ctrl, D_ctrl) if experiment.excitation_feedforward else (0.0, 0.0)

    dt, n_sub, T = experiment.dt, experiment.substeps, experiment.T
    s = np.array(s0, dtype=float)
    states, H, Hd, e, tau_log = [], [], [], [], []
    for k in range(experiment.n_samples + 1):
        t = k * T
        q, v, eps, yf = s[:nq], s[nq:2 * nq], s[2 * nq:2 * nq + m], s[2 * nq + m:2 * nq + 2 * m]
        qm, vm = q, v
        if experiment.mode == "sampled":
            qm_now, vm_now = measure(experiment, q, v, None if noise is None else noise[k])
            # With the delay, the controller acts on the previous sample's measurement.
            qm, vm = (s[2 * nq + 2 * m:3 * nq + 2 * m], s[3 * nq + 2 * m:]) if experiment.delay else (qm_now, vm_now)
        tau, e_ctrl, dyf = controller(experiment, model, p_ctrl, gains, qm, vm, eps, yf, t, H0, plane, passive=passive,
                                      task=task, f_known=known(t))
        states.append(s.copy())
        H_k, R_k = task.coordinates(model, q, p_plant)
        H.append(H_k)
        Hd.append(reference_signal(experiment, t, H0, plane)[0])
        e.append(task.error(Hd[-1], H_k, R_k))
        tau_log.append(tau)
        if experiment.mode == "sampled":
            for j in range(n_sub):
                t0 = t + j * dt
                k1q, k1v = v, accel(q, v, tau, t0)
                k2q, k2v = v + dt / 2 * k1v, accel(q + dt / 2 * k1q, v + dt / 2 * k1v, tau, t0 + dt / 2)
                k3q, k3v = v + dt / 2 * k2v, accel(q + dt / 2 * k2q, v + dt / 2 * k2v, tau, t0 + dt / 2)
                k4q, k4v = v + dt * k3v, accel(q + dt * k3q, v + dt * k3v, tau, t0 + dt)
                q = q + dt / 6 * (k1q + 2 * k2q + 2 * k3q + k4q)
                v = v + dt / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
            if experiment.controller == "zn":
                N, Td = gains[2 * m:], zn_settings(gains[:m], gains[m:2 * m])[2]
                yf = yf + (1 - np.exp(-T * N / Td)) * (task.coordinates(model, qm, p_ctrl)[0] - yf)
            s = np.concatenate([q, v, eps + T * e_ctrl, yf] + ([qm_now, vm_now] if experiment.delay else []))
        else:
            def rhs(z, time):
                tz, ez, dz = controller(experiment, model, p_ctrl, gains, z[:nq], z[nq:2 * nq],
                                        z[2 * nq:2 * nq + m], z[2 * nq + m:], time, H0, plane, passive=passive,
                                        task=task, f_known=known(time))
                return np.concatenate([z[nq:2 * nq], accel(z[:nq], z[nq:2 * nq], tz, time), ez, dz])

            for j in range(n_sub):
                t0 = t + j * dt
                k1 = rhs(s, t0)
                k2 = rhs(s + dt / 2 * k1, t0 + dt / 2)
                k3 = rhs(s + dt / 2 * k2, t0 + dt / 2)
                k4 = rhs(s + dt * k3, t0 + dt)
                s = s + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    states = np.array(states)
    return states, {"H": np.array(H), "Hd": np.array(Hd), "e": np.array(e), "tau": np.array(tau_log),
                    "base": (states[:, bases] - x_eq) if len(bases) > 1 else states[:, bases[0]] - x_eq}
