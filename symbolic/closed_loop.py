"""The closed loop as one CasADi Function: controller (Eqs. 18-20, 31) + plant + RK4.

``step(s, t, w, gains, p_plant, p_ctrl, ref, cfg) -> (s_next, obs)`` advances the closed loop by
one sampling period T and reports the sample at t. The plant is Pinocchio's model through the
parametric functions at ``p_plant``; the controller is a *separate* computation with its own
model (the same functions at ``p_ctrl``: exact CCTC when p_ctrl = p_plant, ACCTC otherwise; or
the paper's printed terms), so the closed loop never collapses algebraically into xddot = J+ a.

Inputs (all column vectors; m task axes, nq joints, np parameters):

- ``s``: [q, v, eps, yf, (q_prev, v_prev if delayed)], eps = integral of the controller's error
  (Eq. 18: the integral, not the printed e-dot), yf = the ZN filter state;
- ``t``: time of the sample, s; ``w``: measurement noise [on q, on v] for this sample;
- ``gains``: [Kp (m), Kd (m), Ki (m)], or for ZN [ku (m), tu (m), N (m)];
- ``ref``: [H0 (m), step (m), move_time, circle_radius, circle_period];
- ``cfg``: see :data:`CFG`.

``obs`` is [H, Hd, e, tau, x_b - x_eq, bad, progress, outside] (see :data:`OBS`): the true tip
(plant kinematics) and error, the torque applied over [t, t + T) (sampled mode) or the
controller's output at t (continuous mode), the base displacement from static equilibrium, a
flag for a state out of bounds, the step-response progress (H - H0)/step per axis and whether
the error is outside the 2 % band.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from oscarm.errors import OscarmError
from oscarm.runtime.experiment import Experiment

#: Numeric options of the loop, in the order of the ``cfg`` input.
CFG = ("dt", "dls_damping", "dls_threshold", "null_space_gain", "quantization", "torque_limit",
       "disturbance_amplitude", "disturbance_time", "disturbance_frequency", "impulse_width",
       "x_eq", "base_bound")


def obs_layout(m: int, nq: int) -> dict[str, slice]:
    """Slices of the observation vector."""
    names = [("H", m), ("Hd", m), ("e", m), ("tau", nq), ("base", 1), ("bad", 1), ("progress", m), ("outside", m)]
    out, at = {}, 0
    for name, size in names:
        out[name] = slice(at, at + size)
        at += size
    return out


def structural_key(experiment: Experiment) -> dict:
    """The experiment's fields that change the generated code (the rest are run-time inputs)."""
    return {
        "controller": experiment.controller,
        "mode": experiment.mode,
        "substeps": experiment.substeps,
        "reference": experiment.reference,
        "disturbance": experiment.disturbance,
        "pseudo_inverse": experiment.pseudo_inverse,
        "cancel_spring": experiment.cancel_spring,
        "cancel_damper": experiment.cancel_damper,
        "estimate": experiment.estimate,
        "delay": experiment.delay,
        # Measurement noise and quantisation are structural: without them the controller sees
        # q itself, and its sines and cosines are shared with the plant's first RK4 stage.
        "noise": experiment.noise_std > 0,
        "quantized": experiment.quantization > 0,
        # Null-space damping and torque limits cost ~15 % of a continuous-mode step; a kernel
        # without them is built when they are off (their values stay run-time inputs).
        "null_space": experiment.null_space_gain > 0,
        "saturated": math.isfinite(experiment.torque_limit),
    }


def reference(kind: str, t, H0, step, move_time, radius, period):
    """Hd, dHd/dt, d2Hd/dt2 at time t (casadi expressions)."""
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
        if m != 2:
            raise OscarmError("the circle reference needs two task axes")
        w = 2 * np.pi / period
        c, sn = ca.cos(w * t), ca.sin(w * t)
        centre = H0 - ca.vertcat(radius, 0)
        return (centre + radius * ca.vertcat(c, sn), radius * w * ca.vertcat(-sn, c),
                -radius * w**2 * ca.vertcat(c, sn))
    raise OscarmError(f"unknown reference {kind!r}")


def pseudo_inverse(kind: str, J, M, damping, threshold):
    """J+ of Eq. 13, damped least squares, or the dynamically consistent inverse."""
    m = J.size1()
    JJt = ca.mtimes(J, J.T)
    if kind == "pinv":
        return ca.mtimes(J.T, ca.inv(JJt))
    if kind == "dls":
        # Smallest singular value of J from the smallest eigenvalue of J J^T (2x2 closed form
        # for two task axes; for more, the determinant bound is used as its proxy).
        if m == 2:
            tr, det = JJt[0, 0] + JJt[1, 1], JJt[0, 0] * JJt[1, 1] - JJt[0, 1] * JJt[1, 0]
            lam_min = tr / 2 - ca.sqrt(ca.fmax(tr * tr / 4 - det, 0))
        else:
            lam_min = ca.det(JJt) ** (1.0 / m)
        sigma = ca.sqrt(ca.fmax(lam_min, 0))
        ratio = sigma / ca.fmax(threshold, 1e-300)
        lam2 = ca.if_else(sigma < threshold, damping**2 * (1 - ratio**2), 0)
        return ca.mtimes(J.T, ca.inv(JJt + lam2 * ca.SX.eye(m)))
    if kind == "dynamic":
        Minv_Jt = ca.solve(M, J.T)
        return ca.mtimes(Minv_Jt, ca.inv(ca.mtimes(J, Minv_Jt)))
    raise OscarmError(f"unknown pseudo-inverse {kind!r}")


class _Model:
    """The terms one side of the loop (plant or controller) needs, as casadi calls."""

    def __init__(self, functions: dict, p):
        self.f, self.p = functions, p

    def has(self, name: str) -> bool:
        return name in self.__dict__["f"]

    def __getattr__(self, name):
        fn = self.__dict__["f"][name]
        p = self.__dict__["p"]
        return lambda *args: fn(*args, p) if p is not None else fn(*args)


def build_step(symbolic, experiment: Experiment, controller_functions: dict | None = None) -> ca.Function:
    """Build the closed-loop ``step`` Function (see the module docstring).

    Parameters
    ----------
    symbolic : oscarm.symbolic.SymbolicModel
        The *parametric* model: the plant, and the controller's model unless overridden.
    experiment : Experiment
        Its structural fields shape the code; numeric fields are run-time inputs.
    controller_functions : dict of str to casadi.Function, optional
        The controller's model (M, nle, K, D, J, Jdot, tip taking ``p``), e.g. the paper's
        printed terms; defaults to ``symbolic.functions``.
    """
    if not symbolic.parametric:
        raise OscarmError("the closed loop is built from the parametric model")
    description = symbolic.description
    nq, m, npar = description.nq, len(description.task_rows), len(symbolic.parameter_names)
    pmodel = description.pinocchio_model()
    lower, upper = pmodel.lowerPositionLimit, pmodel.upperPositionLimit
    base = description.joint_names.index(description.params.base_joint)
    delayed = experiment.delay
    ns = 2 * nq + 2 * m + (2 * nq if delayed else 0)

    s = ca.SX.sym("s", ns)
    t = ca.SX.sym("t")
    w = ca.SX.sym("w", 2 * nq)
    gains = ca.SX.sym("gains", 3 * m)
    p_plant = ca.SX.sym("p_plant", npar)
    p_ctrl = ca.SX.sym("p_ctrl", npar)
    ref = ca.SX.sym("ref", 2 * m + 3)
    cfg = ca.SX.sym("cfg", len(CFG))
    c = {name: cfg[i] for i, name in enumerate(CFG)}
    H0, step_size = ref[:m], ref[m:2 * m]
    move_time, radius, period = ref[2 * m], ref[2 * m + 1], ref[2 * m + 2]
    plant = _Model(symbolic.functions, p_plant)
    ctrl = _Model(controller_functions or symbolic.functions, p_ctrl)
    B = ca.DM.zeros(nq)
    B[base] = 1.0

    def f_d(time):
        kind = experiment.disturbance
        if kind == "none":
            return 0
        if kind == "impulse":
            start = c["disturbance_time"]
            return ca.if_else(ca.logic_and(time >= start, time < start + c["impulse_width"]), c["disturbance_amplitude"], 0)
        return c["disturbance_amplitude"] * ca.sin(2 * np.pi * c["disturbance_frequency"] * time)

    def controller(qm, vm, eps, yf, time):
        """tau (nq), the controller's error e (m) and the filter derivative dyf (m)."""
        H, J, Jd = ctrl.tip(qm), ctrl.J(qm), ctrl.Jdot(qm, vm)
        Hd, dHd, ddHd = reference(experiment.reference, time, H0, step_size, move_time, radius, period)
        e = Hd - H
        Jv = ca.mtimes(J, vm)
        de = dHd - Jv
        if experiment.controller == "cctc":
            Kp, Kd, Ki = gains[:m], gains[m:2 * m], gains[2 * m:]
            u = Kd * de + Kp * e + Ki * eps
            dyf = ca.SX.zeros(m)
        else:  # Ziegler-Nichols, Eq. 31: derivative on the measurement, filtered by 1/(1 + s Td/N)
            ku, tu, N = gains[:m], gains[m:2 * m], gains[2 * m:]
            kc, Ti, Td = 0.6 * ku, 0.5 * tu, 0.125 * tu
            dyf = (H - yf) * N / Td
            u = kc * (e + eps / Ti - Td * dyf)
        a = ddHd - ca.mtimes(Jd, vm) + u
        # M is needed for the dynamically consistent J+; otherwise M qdd + nle is one pass of
        # the recursive Newton-Euler algorithm (same value, without the joint-space inertia).
        M = ctrl.M(qm) if experiment.pseudo_inverse == "dynamic" or not ctrl.has("rnea") else None
        Jp = pseudo_inverse(experiment.pseudo_inverse, J, M, c["dls_damping"], c["dls_threshold"])
        qdd = ca.mtimes(Jp, a)
        if experiment.null_space_gain > 0:
            # (I - J+ J)(-K_n v), with J v shared with the error rate above.
            qdd += -c["null_space_gain"] * (vm - ca.mtimes(Jp, Jv))
        tau = ctrl.rnea(qm, vm, qdd) if M is None else ca.mtimes(M, qdd) + ctrl.nle(qm, vm)
        if experiment.cancel_spring:
            tau += ca.mtimes(ctrl.K(), qm)
        if experiment.cancel_damper:
            tau += ca.mtimes(ctrl.D(), vm)
        if math.isfinite(experiment.torque_limit):
            limit = c["torque_limit"]
            tau = ca.fmin(ca.fmax(tau, -limit), limit)
        return tau, e, dyf

    def accel(q, v, tau, time):
        force = tau - ca.mtimes(plant.K(), q) - ca.mtimes(plant.D(), v) + B * f_d(time)
        return plant.aba(q, v, force)

    q, v = s[:nq], s[nq:2 * nq]
    eps, yf = s[2 * nq:2 * nq + m], s[2 * nq + m:2 * nq + 2 * m]
    dt = c["dt"]
    n_sub = experiment.substeps
    T = n_sub * dt

    if experiment.mode == "sampled":
        noisy = experiment.noise_std > 0
        qm_now = q + w[:nq] if noisy else q
        vm_now = v + w[nq:] if noisy else v
        if experiment.quantization > 0:
            quant = c["quantization"]
            qm_now = quant * ca.floor(qm_now / quant + 0.5)
        if delayed:
            qm, vm = s[2 * nq + 2 * m:3 * nq + 2 * m], s[3 * nq + 2 * m:]
        else:
            qm, vm = qm_now, vm_now
        tau, e_ctrl, dyf = controller(qm, vm, eps, yf, t)
        qk, vk = q, v
        for j in range(n_sub):
            t0 = t + j * dt
            k1q, k1v = vk, accel(qk, vk, tau, t0)
            k2q, k2v = vk + dt / 2 * k1v, accel(qk + dt / 2 * k1q, vk + dt / 2 * k1v, tau, t0 + dt / 2)
            k3q, k3v = vk + dt / 2 * k2v, accel(qk + dt / 2 * k2q, vk + dt / 2 * k2v, tau, t0 + dt / 2)
            k4q, k4v = vk + dt * k3v, accel(qk + dt * k3q, vk + dt * k3v, tau, t0 + dt)
            qk = qk + dt / 6 * (k1q + 2 * k2q + 2 * k3q + k4q)
            vk = vk + dt / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
        eps_next = eps + T * e_ctrl
        if experiment.controller == "zn":
            # Exact discretisation of the first-order filter over one period.
            ZN_N, Td = gains[2 * m:], 0.125 * gains[m:2 * m]
            H_meas = ctrl.tip(qm)
            yf_next = yf + (1 - ca.exp(-T * ZN_N / Td)) * (H_meas - yf)
        else:
            yf_next = yf
        parts = [qk, vk, eps_next, yf_next] + ([qm_now, vm_now] if delayed else [])
        s_next = ca.vertcat(*parts)
        tau_obs = tau
    else:
        def rhs(z, time):
            qz, vz = z[:nq], z[nq:2 * nq]
            tau_z, e_z, dyf_z = controller(qz, vz, z[2 * nq:2 * nq + m], z[2 * nq + m:], time)
            return ca.vertcat(vz, accel(qz, vz, tau_z, time), e_z, dyf_z)

        z = s
        for j in range(n_sub):
            t0 = t + j * dt
            k1 = rhs(z, t0)
            k2 = rhs(z + dt / 2 * k1, t0 + dt / 2)
            k3 = rhs(z + dt / 2 * k2, t0 + dt / 2)
            k4 = rhs(z + dt * k3, t0 + dt)
            z = z + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        s_next = z
        tau_obs = controller(q, v, eps, yf, t)[0]

    H_true = plant.tip(q)
    Hd, _, _ = reference(experiment.reference, t, H0, step_size, move_time, radius, period)
    e_true = Hd - H_true
    base_rel = q[base] - c["x_eq"]
    out_of_bounds = ca.fabs(base_rel) > c["base_bound"]
    for i in range(nq):
        if i != base and np.isfinite(lower[i]) and np.isfinite(upper[i]):
            out_of_bounds = ca.logic_or(out_of_bounds, ca.logic_or(q[i] < lower[i], q[i] > upper[i]))
    has_step = ca.fabs(step_size) > 0
    safe_step = ca.if_else(has_step, step_size, 1)
    progress = ca.if_else(has_step, (H_true - H0) / safe_step, 0)
    outside = ca.if_else(ca.logic_and(has_step, ca.fabs(e_true) > 0.02 * ca.fabs(step_size)), 1, 0)
    obs = ca.vertcat(H_true, Hd, e_true, tau_obs, base_rel, ca.if_else(out_of_bounds, 1, 0), progress, outside)
    return ca.Function(
        "step", [s, t, w, gains, p_plant, p_ctrl, ref, cfg], [s_next, obs],
        ["s", "t", "w", "gains", "p_plant", "p_ctrl", "ref", "cfg"], ["s_next", "obs"],
    )


_SIM_COMMON = r"""
/* ---- oscarm closed-loop drivers: the loop over samples and designs, with online metrics ---- */
#include <math.h>
#include <string.h>
#define OSC_NS @NS@
#define OSC_NOBS @NOBS@
#define OSC_M @M@
#define OSC_NQ @NQ@
#define OSC_NMET (4 * OSC_M + 4 + OSC_NQ)
#define OSC_NIN 6 /* w, gains, p_plant, p_ctrl, ref, cfg */
static const int osc_in_size[OSC_NIN] = {@INSIZES@};

/* Samples simulated so far by this call, over all designs, into the caller's counter (NULL:
   none), which another thread may read while the call runs (a progress display). */
#define OSC_PROGRESS(count) do { if (progress) __atomic_fetch_add(progress, (long long)(count), __ATOMIC_RELAXED); } while (0)

/* Online metrics of one design; obs[i * stride] is observation entry i. */
typedef struct {
  double sum_e2[OSC_M], sum_abs_tail[OSC_M], max_progress[OSC_M], sum_tau2[OSC_NQ];
  double sum_base2, max_base, diverged_at;
  long long last_out[OSC_M], n_tail;
  int diverged;
} osc_acc;

static void osc_acc_init(osc_acc* a) {
  int i;
  memset(a, 0, sizeof(*a));
  for (i = 0; i < OSC_M; ++i) a->max_progress[i] = -INFINITY;
  a->diverged_at = NAN;
}

/* Account for sample k at time t; returns 1 if the design diverged at this sample. */
static int osc_acc_sample(osc_acc* a, const double* obs, long long stride, long long k, double t, long long window_start) {
  int i;
  for (i = 0; i < OSC_NOBS; ++i) if (!isfinite(obs[i * stride])) { a->diverged = 1; break; }
  if (!a->diverged && obs[@BAD@ * stride] != 0) a->diverged = 1;
  if (a->diverged) { a->diverged_at = t; return 1; }
  if (k >= 1) {
    for (i = 0; i < OSC_M; ++i) {
      double e = obs[(@E@ + i) * stride], progress = obs[(@PROGRESS@ + i) * stride];
      a->sum_e2[i] += e * e;
      if (k >= window_start) a->sum_abs_tail[i] += fabs(e);
      if (progress > a->max_progress[i]) a->max_progress[i] = progress;
      if (obs[(@OUTSIDE@ + i) * stride] != 0) a->last_out[i] = k;
    }
    if (k >= window_start) ++a->n_tail;
    for (i = 0; i < OSC_NQ; ++i) { double tau = obs[(@TAU@ + i) * stride]; a->sum_tau2[i] += tau * tau; }
    { double b = obs[@BASE@ * stride]; a->sum_base2 += b * b; if (fabs(b) > a->max_base) a->max_base = fabs(b); }
  }
  return 0;
}

static void osc_acc_finish(const osc_acc* a, double* met, long long n_samples, double T) {
  int i;
  if (a->diverged) {
    for (i = 0; i < OSC_NMET; ++i) met[i] = NAN;
    met[OSC_NMET - 2] = 1;
    met[OSC_NMET - 1] = a->diverged_at;
    return;
  }
  for (i = 0; i < OSC_M; ++i) {
    met[i] = sqrt(a->sum_e2[i] / (double)n_samples);
    met[OSC_M + i] = a->last_out[i] == n_samples ? NAN : (a->last_out[i] == 0 ? 0.0 : (double)(a->last_out[i] + 1) * T);
    met[2 * OSC_M + i] = a->max_progress[i] > 1 ? a->max_progress[i] - 1 : 0.0;
    met[3 * OSC_M + i] = a->n_tail ? a->sum_abs_tail[i] / (double)a->n_tail : NAN;
  }
  met[4 * OSC_M] = sqrt(a->sum_base2 / (double)n_samples);
  met[4 * OSC_M + 1] = a->max_base;
  for (i = 0; i < OSC_NQ; ++i) met[4 * OSC_M + 2 + i] = sqrt(a->sum_tau2[i] / (double)n_samples);
  met[OSC_NMET - 2] = 0;
  met[OSC_NMET - 1] = NAN;
}

static void osc_fill_nan(double* traj, long long from, long long n_samples, int width) {
  long long k;
  int i;
  if (!traj) return;
  for (k = from < 0 ? 0 : from; k <= n_samples; ++k) for (i = 0; i < width; ++i) traj[k * width + i] = NAN;
}

/* The reference driver: CasADi's generated step, one design at a time.
   Input j of design d at sample k: in[j] + d * stride_design[j] + k * stride_sample[j].
   obs_out, state_out: NULL, or (n_designs, n_samples + 1, OSC_NOBS | OSC_NS) trajectories.
   metrics: (n_designs, OSC_NMET): per axis rms, settling time, overshoot, steady-state error;
   base rms, base peak, effort rms per actuator, diverged, diverged_at (see oscarm.runtime).
   progress: NULL, or a counter the driver adds the samples it has simulated to. */
CASADI_SYMBOL_EXPORT int oscarm_simulate(long long n_designs, long long n_samples, double T,
    const casadi_real* s0, long long s0_stride, const casadi_real* const* in,
    const long long* stride_design, const long long* stride_sample,
    casadi_real* obs_out, casadi_real* state_out, casadi_real* metrics, long long window_start,
    int nthreads, long long* progress) {
  casadi_int sz_arg, sz_res, sz_iw, sz_w;
  long long d;
  oscarm_step_work(&sz_arg, &sz_res, &sz_iw, &sz_w);
#pragma omp parallel num_threads(nthreads > 0 ? nthreads : 1) if(n_designs > 1)
  {
    const casadi_real** arg = (const casadi_real**)calloc(sz_arg + 1, sizeof(*arg));
    casadi_real** res = (casadi_real**)calloc(sz_res + 1, sizeof(*res));
    casadi_int* iw = (casadi_int*)malloc((sz_iw + 1) * sizeof(*iw));
    casadi_real* w = (casadi_real*)malloc((sz_w + 1) * sizeof(*w));
#pragma omp for schedule(dynamic, 1)
    for (d = 0; d < n_designs; ++d) {
      casadi_real s[OSC_NS], s_next[OSC_NS], obs[OSC_NOBS], t;
      double* obs_d = obs_out ? obs_out + d * (n_samples + 1) * OSC_NOBS : 0;
      double* state_d = state_out ? state_out + d * (n_samples + 1) * OSC_NS : 0;
      osc_acc acc;
      long long k;
      int i, j;
      osc_acc_init(&acc);
      for (i = 0; i < OSC_NS; ++i) s[i] = s0[d * s0_stride + i];
      arg[0] = s; arg[1] = &t; res[0] = s_next; res[1] = obs;
      long long counted = 0;
      for (k = 0; k <= n_samples; ++k) {
        if ((k & 1023) == 1023) { OSC_PROGRESS(1024); counted += 1024; }
        t = (double)k * T;
        for (j = 0; j < OSC_NIN; ++j) arg[2 + j] = in[j] + d * stride_design[j] + k * stride_sample[j];
        if (oscarm_step(arg, res, iw, w, 0)) { acc.diverged = 1; acc.diverged_at = t; break; }
        if (state_d) memcpy(state_d + k * OSC_NS, s, sizeof(s));
        if (obs_d) memcpy(obs_d + k * OSC_NOBS, obs, sizeof(obs));
        if (osc_acc_sample(&acc, obs, 1, k, t, window_start)) break;
        if (k == n_samples) break;
        for (i = 0; i < OSC_NS; ++i) if (!isfinite(s_next[i])) { acc.diverged = 1; acc.diverged_at = t + T; break; }
        if (acc.diverged) break;
        memcpy(s, s_next, sizeof(s));
      }
      if (acc.diverged) {
        long long from = (long long)llround(acc.diverged_at / T);
        osc_fill_nan(state_d, from, n_samples, OSC_NS);
        osc_fill_nan(obs_d, from, n_samples, OSC_NOBS);
      }
      osc_acc_finish(&acc, metrics + d * OSC_NMET, n_samples, T);
      OSC_PROGRESS((n_samples + 1) - counted);
    }
    free(arg); free(res); free(iw); free(w);
  }
  return 0;
}
"""

_SIM_BLOCK = r"""
/* One block of the fast driver: the emitted step, @W@ designs per call in structure-of-arrays
   layout, designs d0 .. d0 + lanes - 1 (a short block would repeat its last design in the
   spare lanes and discard them; oscarm_simulate_fast gives this code full blocks). The metrics
   are accumulated lane-parallel for every lane, diverged or not: a diverged design's metrics
   are discarded at the end, so no lane needs masking in the loop. */
static void osc_run_block@W@(long long d0, long long lanes, long long n_samples, double T,
    const double* s0, long long s0_stride, const double* const* in, const long long* stride_design,
    const long long* stride_sample, double* obs_out, double* state_out, double* metrics, long long window_start,
    long long* progress) {
  double s[OSC_NS * @W@], s_next[OSC_NS * @W@], obs[OSC_NOBS * @W@], tt[@W@];
  double inbuf[OSC_NIN][@MAXIN@ * @W@], invariant[@NINV@ * @W@ + 1];
  double sum_e2[OSC_M][@W@], sum_tail[OSC_M][@W@], max_progress[OSC_M][@W@], last_out[OSC_M][@W@];
  double sum_tau2[OSC_NQ][@W@], sum_base2[@W@], max_base[@W@], nonfinite[@W@], diverged_at[@W@];
  const double* args[2 + OSC_NIN];
  double* outs[2];
  int done[@W@];
  long long k, n_tail = 0;
  int i, j, l, a, alive = (int)lanes;
  for (l = 0; l < @W@; ++l) {
    long long d = d0 + (l < lanes ? l : lanes - 1);
    done[l] = l >= lanes;
    diverged_at[l] = NAN;
    sum_base2[l] = 0; max_base[l] = 0;
    for (a = 0; a < OSC_M; ++a) { sum_e2[a][l] = 0; sum_tail[a][l] = 0; max_progress[a][l] = -INFINITY; last_out[a][l] = 0; }
    for (i = 0; i < OSC_NQ; ++i) sum_tau2[i][l] = 0;
    for (i = 0; i < OSC_NS; ++i) s[i * @W@ + l] = s0[d * s0_stride + i];
    for (j = 0; j < OSC_NIN; ++j)
      for (i = 0; i < osc_in_size[j]; ++i) inbuf[j][i * @W@ + l] = in[j][d * stride_design[j] + i];
  }
  args[0] = s; args[1] = tt;
  for (j = 0; j < OSC_NIN; ++j) args[2 + j] = inbuf[j];
  outs[0] = s_next; outs[1] = obs;
  /* What depends on the design's gains, parameters, reference and options alone, once. */
  oscarm_loop_soa@W@_invariant(args, invariant);
  long long counted = 0;
  for (k = 0; k <= n_samples && alive > 0; ++k) {
    double t = (double)k * T;
    if ((k & 1023) == 1023) { OSC_PROGRESS(1024 * lanes); counted += 1024; }
    for (l = 0; l < @W@; ++l) tt[l] = t;
    int refresh = 0;
    for (j = 0; j < OSC_NIN; ++j)
      if (stride_sample[j] && k > 0) {
        refresh |= j > 0; /* every input but w is hoisted */
        for (l = 0; l < @W@; ++l) {
          long long d = d0 + (l < lanes ? l : lanes - 1);
          for (i = 0; i < osc_in_size[j]; ++i) inbuf[j][i * @W@ + l] = in[j][d * stride_design[j] + k * stride_sample[j] + i];
        }
      }
    if (refresh) oscarm_loop_soa@W@_invariant(args, invariant);
    oscarm_loop_soa@W@(args, outs, invariant);
    if (state_out || obs_out)
      for (l = 0; l < lanes; ++l) {
        long long d = d0 + l;
        if (done[l]) continue;
        if (state_out) for (i = 0; i < OSC_NS; ++i) state_out[(d * (n_samples + 1) + k) * OSC_NS + i] = s[i * @W@ + l];
        if (obs_out) for (i = 0; i < OSC_NOBS; ++i) obs_out[(d * (n_samples + 1) + k) * OSC_NOBS + i] = obs[i * @W@ + l];
      }
    /* x * 0 is NaN exactly when x is NaN or infinite. */
    for (l = 0; l < @W@; ++l) nonfinite[l] = obs[@BAD@ * @W@ + l];
    for (i = 0; i < OSC_NOBS; ++i)
      for (l = 0; l < @W@; ++l) nonfinite[l] += obs[i * @W@ + l] * 0.0;
    for (l = 0; l < lanes; ++l)
      if (!done[l] && nonfinite[l] != 0) { done[l] = 1; --alive; diverged_at[l] = t; }
    if (k >= 1) {
      const int tail = k >= window_start;
      n_tail += tail;
      for (a = 0; a < OSC_M; ++a)
        for (l = 0; l < @W@; ++l) {
          double e = obs[(@E@ + a) * @W@ + l], progress = obs[(@PROGRESS@ + a) * @W@ + l];
          sum_e2[a][l] += e * e;
          sum_tail[a][l] += tail ? fabs(e) : 0.0;
          max_progress[a][l] = progress > max_progress[a][l] ? progress : max_progress[a][l];
          last_out[a][l] = obs[(@OUTSIDE@ + a) * @W@ + l] != 0 ? (double)k : last_out[a][l];
        }
      for (i = 0; i < OSC_NQ; ++i)
        for (l = 0; l < @W@; ++l) { double tau = obs[(@TAU@ + i) * @W@ + l]; sum_tau2[i][l] += tau * tau; }
      for (l = 0; l < @W@; ++l) {
        double b = obs[@BASE@ * @W@ + l];
        sum_base2[l] += b * b;
        max_base[l] = fabs(b) > max_base[l] ? fabs(b) : max_base[l];
      }
    }
    if (k == n_samples) break;
    for (l = 0; l < @W@; ++l) nonfinite[l] = 0;
    for (i = 0; i < OSC_NS; ++i)
      for (l = 0; l < @W@; ++l) nonfinite[l] += s_next[i * @W@ + l] * 0.0;
    for (l = 0; l < lanes; ++l)
      if (!done[l] && nonfinite[l] != 0) { done[l] = 1; --alive; diverged_at[l] = t + T; }
    memcpy(s, s_next, sizeof(s));
  }
  for (l = 0; l < lanes; ++l) {
    long long d = d0 + l;
    osc_acc acc;
    osc_acc_init(&acc);
    if (!isnan(diverged_at[l])) {
      long long from = (long long)llround(diverged_at[l] / T);
      acc.diverged = 1;
      acc.diverged_at = diverged_at[l];
      osc_fill_nan(state_out ? state_out + d * (n_samples + 1) * OSC_NS : 0, from, n_samples, OSC_NS);
      osc_fill_nan(obs_out ? obs_out + d * (n_samples + 1) * OSC_NOBS : 0, from, n_samples, OSC_NOBS);
    }
    for (a = 0; a < OSC_M; ++a) {
      acc.sum_e2[a] = sum_e2[a][l]; acc.sum_abs_tail[a] = sum_tail[a][l];
      acc.max_progress[a] = max_progress[a][l]; acc.last_out[a] = (long long)last_out[a][l];
    }
    for (i = 0; i < OSC_NQ; ++i) acc.sum_tau2[i] = sum_tau2[i][l];
    acc.sum_base2 = sum_base2[l]; acc.max_base = max_base[l]; acc.n_tail = n_tail;
    osc_acc_finish(&acc, metrics + d * OSC_NMET, n_samples, T);
  }
  /* The samples not yet counted: all of them, less the multiples of 1024 counted in the loop. */
  OSC_PROGRESS(lanes * ((n_samples + 1) - counted));
}
"""

_SIM_FAST = r"""
CASADI_SYMBOL_EXPORT int oscarm_simulate_fast(long long n_designs, long long n_samples, double T,
    const casadi_real* s0, long long s0_stride, const casadi_real* const* in,
    const long long* stride_design, const long long* stride_sample,
    casadi_real* obs_out, casadi_real* state_out, casadi_real* metrics, long long window_start,
    int nthreads, long long* progress) {
  /* Full blocks of @W@ designs run in the vector code, the n_designs % @W@ left over one at a time
     in the same step compiled for one lane: the two round identically (the emitter fuses the
     multiply-adds itself), so a design's result does not depend on the batch it is in, bit for
     bit, and no lane is wasted on a short block. */
  long long n_full = n_designs / @W@, n_tasks = n_full + n_designs % @W@, b;
#pragma omp parallel for num_threads(nthreads > 0 ? nthreads : 1) schedule(dynamic, 1) if(n_tasks > 1)
  for (b = 0; b < n_tasks; ++b) {
    if (b < n_full)
      osc_run_block@W@(b * @W@, @W@, n_samples, T, s0, s0_stride, in, stride_design, stride_sample, obs_out, state_out, metrics, window_start, progress);
    else
      osc_run_block1(n_full * @W@ + (b - n_full), 1, n_samples, T, s0, s0_stride, in, stride_design, stride_sample, obs_out, state_out, metrics, window_start, progress);
  }
  return 0;
}

/* One design with the scalar emitted step (no lanes to fill): the single-trajectory path. */
CASADI_SYMBOL_EXPORT int oscarm_simulate_scalar(long long n_designs, long long n_samples, double T,
    const casadi_real* s0, long long s0_stride, const casadi_real* const* in,
    const long long* stride_design, const long long* stride_sample,
    casadi_real* obs_out, casadi_real* state_out, casadi_real* metrics, long long window_start,
    int nthreads, long long* progress) {
  long long d;
#pragma omp parallel for num_threads(nthreads > 0 ? nthreads : 1) schedule(dynamic, 1) if(n_designs > 1)
  for (d = 0; d < n_designs; ++d)
    osc_run_block1(d, 1, n_samples, T, s0, s0_stride, in, stride_design, stride_sample, obs_out, state_out, metrics, window_start, progress);
  return 0;
}
"""

#: Lanes of the vectorised driver: 8 doubles fill an AVX-512 register.
SIMD_WIDTH = 8


#: Inputs of ``step`` that stay fixed over a design's samples (gains, p_plant, p_ctrl, ref, cfg):
#: the fast and scalar paths compute what depends on them alone once per design.
INVARIANT_INPUTS = (3, 4, 5, 6, 7)


def simulation_driver(step: ca.Function, m: int, nq: int) -> str:
    """C of the drivers (reference, fast, scalar) and the emitted step, for this step Function."""
    from oscarm.symbolic.soa import emit_soa, n_invariant

    layout = obs_layout(m, nq)
    ns = step.size1_in(0)
    sizes = [step.size1_in(k) for k in range(2, 8)]
    # codegen.write_sources has already emitted the vector math.
    code = _SIM_COMMON
    for width in sorted({1, SIMD_WIDTH}):
        emitted = emit_soa(step, f"oscarm_loop_soa{width}", width, INVARIANT_INPUTS)
        code += emitted + _SIM_BLOCK.replace("@W@", str(width)).replace(
            "@NINV@", str(n_invariant(emitted, f"oscarm_loop_soa{width}")))
    code += _SIM_FAST.replace("@W@", str(SIMD_WIDTH))
    values = {"@NS@": ns, "@NOBS@": layout["outside"].stop, "@M@": m, "@NQ@": nq, "@BAD@": layout["bad"].start,
              "@E@": layout["e"].start, "@PROGRESS@": layout["progress"].start, "@OUTSIDE@": layout["outside"].start,
              "@TAU@": layout["tau"].start, "@BASE@": layout["base"].start,
              "@INSIZES@": ", ".join(map(str, sizes)), "@MAXIN@": max(sizes)}
    for key, value in values.items():
        code = code.replace(key, str(value))
    return code


def generate_closed_loop(description, experiment: Experiment, *, force: bool = False, root=None):
    """Generate and compile the closed-loop kernel for an experiment's structure (cached).

    The kernel depends on the model's structure and on :func:`structural_key`; gains, parameter
    sets, references, disturbances and every other numeric option are run-time inputs, so one
    build serves a whole sweep.

    Returns
    -------
    oscarm.symbolic.GeneratedModel
    """
    import hashlib
    import time
    from pathlib import Path

    from oscarm.symbolic.codegen import (
        _digest, build_cached, compile_library, compiler_identity, find_compiler, finish_manifest,
        generated_root, hash_inputs, write_sources,
    )
    from oscarm.symbolic.derive import derive

    root = Path(root) if root is not None else generated_root()
    compiler = compiler_identity(tuple(find_compiler()))
    inputs = hash_inputs(description, True, compiler)
    inputs["variant"] = "closed-loop"
    inputs["closed_loop"] = structural_key(experiment)
    here = Path(__file__).resolve().parent
    inputs["closed_loop_sha256"] = hashlib.sha256(
        b"".join((here / f).read_bytes() for f in ("closed_loop.py", "paper_estimate.py", "soa.py"))
    ).hexdigest()
    digest = _digest(inputs)

    def builder(tmp):
        started = time.perf_counter()
        symbolic = derive(description, parametric=True)
        controller_functions = None
        if experiment.estimate != "model":
            from oscarm.symbolic.paper_estimate import paper_functions

            controller_functions = paper_functions(symbolic, corrected=experiment.estimate == "paper-corrected")
        step = build_step(symbolic, experiment, controller_functions)
        nq, m = description.nq, len(description.task_rows)
        ns = step.size1_in(0)
        table = write_sources({"step": step}, tmp, simulation_driver(step, m, nq))
        compile_library(tmp, inputs)
        return finish_manifest(tmp, {
            "model": description.params.name,
            "variant": "closed-loop",
            "hash": digest,
            "joint_names": list(description.joint_names),
            "task_axes": list(description.params.task_axes),
            "parameter_names": list(symbolic.parameter_names),
            "closed_loop": {"ns": ns, "m": m, "nq": nq, "obs": {k: [v.start, v.stop] for k, v in obs_layout(m, nq).items()},
                            "cfg": list(CFG)},
            "inputs": inputs,
            "functions": table,
        }, started)

    name = f"{description.params.name}-loop-{digest}"
    return build_cached(root, name, digest, builder, force)
