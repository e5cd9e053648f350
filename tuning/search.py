"""Beyond the paper: full gain grids, a global optimiser baseline, and robustness to model error.

All three run through the batched compiled closed loop in metrics-only mode:

- :func:`grid_sweep`: every (Kp, Kd, Ki) combination of three value lists on one axis (the other
  axis held at Kp = 40, Kd = 10, Ki = 0); designs that violate Eq. 22 are flagged and skipped;
- :func:`differential_evolution_gains`: scipy's differential evolution over log-gains minimising
  the same RMS objective as the modification process, each generation one batch;
- :func:`robustness`: seeded Monte Carlo of ACCTC (Eq. 20): the controller's model scaled by
  random factors on every mass, length and stiffness, the plant exact.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from oscarm.runtime.experiment import Experiment, Gains
from oscarm.tuning.sweeps import axis_gains


def grid_sweep(Kp_values, Kd_values, Ki_values, axis: str = "x", experiment: Experiment | None = None, *,
               simulator=None, progress: bool = False) -> dict:
    """RMS error of every gain combination on one axis.

    Returns
    -------
    dict
        ``rms`` and ``settling_time`` of shape (len(Kp), len(Kd), len(Ki)) (NaN where Eq. 22 is
        violated or the design diverged), ``stable`` (Eq. 22) and ``diverged`` flags, the value
        lists, and ``best`` (the gains of least RMS).
    """
    from oscarm.runtime.simulation import Simulator

    sim = simulator or Simulator(experiment)
    P, D, I = np.meshgrid(np.asarray(Kp_values, float), np.asarray(Kd_values, float), np.asarray(Ki_values, float), indexing="ij")
    shape = P.shape
    gains, a = axis_gains(sim, axis, P.ravel(), D.ravel(), I.ravel())
    stable = gains.routh_stable().all(axis=1)
    rms = np.full(P.size, np.nan)
    settling = np.full(P.size, np.nan)
    diverged = np.zeros(P.size, bool)
    if stable.any():
        run = sim.run(Gains(gains.Kp[stable], gains.Kd[stable], gains.Ki[stable]), store_trajectories=False,
                      progress=progress)
        rms[stable] = np.where(run.metrics["diverged"], np.nan, run.metrics["rms"][:, a])
        settling[stable] = run.metrics["settling_time"][:, a]
        diverged[stable] = run.metrics["diverged"]
    best = int(np.nanargmin(rms))
    return {"rms": rms.reshape(shape), "settling_time": settling.reshape(shape), "stable": stable.reshape(shape),
            "diverged": diverged.reshape(shape), "Kp": P[:, 0, 0], "Kd": D[0, :, 0], "Ki": I[0, 0, :],
            "best": {"Kp": float(P.ravel()[best]), "Kd": float(D.ravel()[best]), "Ki": float(I.ravel()[best]),
                     "rms": float(rms[best])}}


def differential_evolution_gains(axis: str = "x", experiment: Experiment | None = None, *, bounds=(0.1, 200.0),
                                 seed: int = 0, maxiter: int = 30, popsize: int = 16, simulator=None) -> dict:
    """Global baseline: scipy's differential evolution over (log Kp, log Kd, log Ki).

    Designs that violate Eq. 22 or diverge cost +inf. Each generation is one batched call.
    """
    from scipy.optimize import differential_evolution

    from oscarm.runtime.simulation import Simulator

    sim = simulator or Simulator(experiment)
    lo, hi = np.log(bounds[0]), np.log(bounds[1])
    evaluations = 0

    def cost(x):
        nonlocal evaluations
        x = np.atleast_2d(np.asarray(x).T) if np.ndim(x) == 2 else np.atleast_2d(x)
        g = np.exp(x)
        gains, a = axis_gains(sim, axis, g[:, 0], g[:, 1], g[:, 2])
        ok = gains.routh_stable().all(axis=1)
        out = np.full(len(g), np.inf)
        if ok.any():
            r = sim.run(Gains(gains.Kp[ok], gains.Kd[ok], gains.Ki[ok]), store_trajectories=False)
            out[ok] = np.where(r.metrics["diverged"], np.inf, r.metrics["rms"][:, a])
        evaluations += len(g)
        return out

    result = differential_evolution(cost, [(lo, hi)] * 3, seed=seed, maxiter=maxiter, popsize=popsize,
                                    vectorized=True, polish=False, tol=1e-8, updating="deferred")
    g = np.exp(result.x)
    return {"Kp": float(g[0]), "Kd": float(g[1]), "Ki": float(g[2]), "rms": float(result.fun),
            "evaluations": evaluations, "generations": int(result.nit)}


def robustness(gains: dict[str, dict], experiment: Experiment | None = None, *, spread: float = 0.1,
               samples: int = 200, seed: int = 0, params=None) -> dict:
    """Seeded Monte Carlo of ACCTC: each sample scales every mass, length and stiffness of the
    controller's model by a factor drawn from U(1 - spread, 1 + spread).

    Returns per-axis RMS statistics (mean, 95th percentile, max) and the divergence count.
    """
    from oscarm.runtime.simulation import Simulator
    from oscarm.urdf import load_description

    description = load_description(params)
    names = description.params.names
    kinds = [description.params.parameters[n].kind for n in names]
    rng = np.random.default_rng(seed)
    scaled = np.array([k in ("mass", "length", "stiffness") for k in kinds])
    factors = np.ones((samples, len(names)))
    factors[:, scaled] = rng.uniform(1 - spread, 1 + spread, (samples, int(scaled.sum())))
    axes = list(description.params.task_axes)
    G = Gains.of([gains[a]["Kp"] for a in axes], [gains[a]["Kd"] for a in axes], [gains[a]["Ki"] for a in axes], len(axes))
    base = experiment or Experiment()
    p = description.params.vector()
    # The controller's model is a run-time input of the kernel: all samples run as one batch.
    sim = Simulator(replace(base, model_error={}), description.params)
    run = sim.run(Gains(np.repeat(G.Kp, samples, 0), np.repeat(G.Kd, samples, 0), np.repeat(G.Ki, samples, 0)),
                  store_trajectories=False, p_ctrl=p[None, :] * factors)
    rms = run.metrics["rms"]
    diverged = run.metrics["diverged"]
    ok = ~diverged

    def stats(values):
        if values.size == 0:  # every sample diverged
            return {"mean": None, "p95": None, "max": None}
        return {"mean": float(np.mean(values)), "p95": float(np.percentile(values, 95)), "max": float(np.max(values))}

    return {axis: stats(rms[ok, a]) for a, axis in enumerate(axes)} | {
        "diverged": int(diverged.sum()), "samples": samples, "spread": spread, "seed": seed}
