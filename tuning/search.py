"""Beyond the paper: full gain grids, a global optimiser baseline, and robustness to model error.

All three run through the batched compiled closed loop in metrics-only mode, on the simulator
they are given (a :class:`~oscarm.runtime.simulation.BoundLoop`: an
:class:`oscarm.simulation.Simulator`, or a loaded kernel bound to an experiment):

- :func:`grid_sweep`: every (Kp, Kd, Ki) combination of three value lists on one axis (the
  other axes held at the default gains); designs that violate Eq. 22 are flagged and skipped;
- :func:`differential_evolution_gains`: scipy's differential evolution over log-gains
  minimising the same RMS objective as the modification process, each generation one batch;
- :func:`robustness`: seeded Monte Carlo of ACCTC (Eq. 20): the controller's model scaled by
  random factors on every mass, length and stiffness (named and typed by the kernel's
  manifest), the plant exact.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np

from oscarm.checks import nearest
from oscarm.errors import InvalidType, InvalidValue
from oscarm.experiment import Gains
from oscarm.records import FrozenDict, freeze, freeze_array, jsonable
from oscarm.runtime.simulation import BoundLoop, check_substeps
from oscarm.tuning.study import UNCERTAIN_KINDS, montecarlo_factors
from oscarm.tuning.sweeps import GAIN_FAMILIES, axis_gains, refuse_zn


@dataclass(frozen=True)
class GridResult:
    """RMS error of every gain combination on one axis (arrays of shape (len(Kp), len(Kd), len(Ki))).

    Attributes
    ----------
    rms, settling_time : ndarray
        m and s; NaN where Eq. 22 is violated or the design diverged.
    stable, diverged : ndarray of bool
        Eq. 22 holds; the design diverged.
    Kp, Kd, Ki : ndarray
        The value lists.
    best : mapping
        The gains of least RMS and that RMS.
    axis : str
    """

    rms: np.ndarray
    settling_time: np.ndarray
    stable: np.ndarray
    diverged: np.ndarray
    Kp: np.ndarray
    Kd: np.ndarray
    Ki: np.ndarray
    best: Mapping[str, float]
    axis: str = "x"

    def __post_init__(self):
        for name in ("rms", "settling_time", "stable", "diverged", "Kp", "Kd", "Ki"):
            object.__setattr__(self, name, freeze_array(getattr(self, name)))
        object.__setattr__(self, "best", FrozenDict(self.best))

    def as_dict(self) -> dict:
        """JSON-able (NaN as None), the keys grid_sweep's dict had: the arrays and ``best``."""
        return {name: jsonable(getattr(self, name)) for name in
                ("rms", "settling_time", "stable", "diverged", "Kp", "Kd", "Ki", "best")}


def grid_sweep(Kp_values, Kd_values, Ki_values, axis: str = "x", *, simulator: BoundLoop,
               progress: bool = False) -> GridResult:
    """RMS error of every gain combination on one axis.

    Parameters
    ----------
    Kp_values, Kd_values, Ki_values : sequence of float
        The values of each gain (1/s^2, 1/s, 1/s^3).
    axis : str
        The task axis whose gains vary (the others stay at the default gains).
    simulator : BoundLoop
        The kernel, experiment and plant to run.
    progress : bool, default False
        A progress bar while the batch runs.

    Returns
    -------
    GridResult
    """
    sim = simulator
    refuse_zn(sim.experiment, "grid_sweep")
    check_substeps(sim.experiment, allow_large=None)
    P, D, I = np.meshgrid(np.asarray(Kp_values, float), np.asarray(Kd_values, float), np.asarray(Ki_values, float),
                          indexing="ij")
    shape = P.shape
    gains, a = axis_gains(sim, axis, P.ravel(), D.ravel(), I.ravel())
    stable = gains.routh_stable().all(axis=1) & sim.stability(gains).designs_stable
    rms = np.full(P.size, np.nan)
    settling = np.full(P.size, np.nan)
    diverged = np.zeros(P.size, bool)
    if stable.any():
        run = sim.run(Gains(gains.Kp[stable], gains.Kd[stable], gains.Ki[stable]), store_trajectories=False,
                      progress=progress)
        rms[stable] = np.where(run.metrics["diverged"], np.nan, run.metrics["rms"][:, a])
        settling[stable] = run.metrics["settling_time"][:, a]
        diverged[stable] = run.metrics["diverged"]
    if np.isnan(rms).all():
        raise InvalidValue("no design of the grid is stable and converges")
    best = int(np.nanargmin(rms))
    return GridResult(rms.reshape(shape), settling.reshape(shape), stable.reshape(shape), diverged.reshape(shape),
                      P[:, 0, 0], D[0, :, 0], I[0, 0, :],
                      {"Kp": float(P.ravel()[best]), "Kd": float(D.ravel()[best]), "Ki": float(I.ravel()[best]),
                       "rms": float(rms[best])}, axis)


@dataclass(frozen=True)
class EvolutionResult:
    """The best gains differential evolution found on one axis, and what it cost."""

    Kp: float
    Kd: float
    Ki: float
    rms: float
    evaluations: int
    generations: int

    def as_dict(self) -> dict:
        """JSON-able: ``Kp``, ``Kd``, ``Ki``, ``rms``, ``evaluations``, ``generations``."""
        return {name: getattr(self, name) for name in ("Kp", "Kd", "Ki", "rms", "evaluations", "generations")}


def differential_evolution_gains(axis: str = "x", *, simulator: BoundLoop, bounds=(0.1, 200.0), seed: int = 0,
                                 maxiter: int = 30, popsize: int = 16) -> EvolutionResult:
    """Global baseline: scipy's differential evolution over (log Kp, log Kd, log Ki).

    Designs that violate Eq. 22 or diverge cost +inf. Each generation is one batched call.

    Parameters
    ----------
    axis : str
        The task axis tuned (the others stay at the default gains).
    simulator : BoundLoop
        The kernel, experiment and plant to run.
    bounds : (float, float)
        The search range of every gain.
    seed : int
        scipy's seed.
    maxiter, popsize : int
        scipy's generations and population factor.

    Returns
    -------
    EvolutionResult
    """
    from scipy.optimize import differential_evolution

    sim = simulator
    refuse_zn(sim.experiment, "differential_evolution_gains")
    check_substeps(sim.experiment, allow_large=None)
    lo, hi = np.log(bounds[0]), np.log(bounds[1])
    evaluations = 0

    def cost(x):
        nonlocal evaluations
        x = np.atleast_2d(np.asarray(x).T) if np.ndim(x) == 2 else np.atleast_2d(x)
        g = np.exp(x)
        gains, a = axis_gains(sim, axis, g[:, 0], g[:, 1], g[:, 2])
        ok = gains.routh_stable().all(axis=1) & sim.stability(gains).designs_stable
        out = np.full(len(g), np.inf)
        if ok.any():
            r = sim.run(Gains(gains.Kp[ok], gains.Kd[ok], gains.Ki[ok]), store_trajectories=False)
            out[ok] = np.where(r.metrics["diverged"], np.inf, r.metrics["rms"][:, a])
        evaluations += len(g)
        return out

    result = differential_evolution(cost, [(lo, hi)] * 3, seed=seed, maxiter=maxiter, popsize=popsize,
                                    vectorized=True, polish=False, tol=1e-8, updating="deferred")
    g = np.exp(result.x)
    return EvolutionResult(float(g[0]), float(g[1]), float(g[2]), float(result.fun), evaluations, int(result.nit))


@dataclass(frozen=True)
class RobustnessResult:
    """A Monte Carlo of ACCTC: per-axis RMS statistics of the samples that did not diverge.

    Attributes
    ----------
    stats : mapping of str to mapping
        Per task axis, ``mean``, ``p95`` and ``max`` of the RMS error (m; None if every
        sample diverged).
    diverged, samples : int
    spread : float
        Factors were drawn from U(1 - spread, 1 + spread).
    seed : int
    scaled : tuple of str
        The parameters scaled.
    """

    stats: Mapping[str, Mapping[str, float | None]]
    diverged: int
    samples: int
    spread: float
    seed: int
    scaled: tuple[str, ...] = ()

    def __post_init__(self):
        object.__setattr__(self, "stats", freeze(jsonable(self.stats)))
        object.__setattr__(self, "scaled", tuple(self.scaled))

    def as_dict(self) -> dict:
        """JSON-able: the per-axis statistics by axis, then ``diverged``, ``samples``, ``spread``, ``seed``."""
        return {**jsonable(self.stats), "diverged": self.diverged, "samples": self.samples, "spread": self.spread,
                "seed": self.seed}


def _one_design(gains, axes: tuple[str, ...]) -> Gains:
    """One design's gains: a :class:`Gains` of one row, or Kp, Kd, Ki per task axis."""
    if isinstance(gains, Gains):
        if gains.Kp.shape != (1, len(axes)):
            raise InvalidValue(f"gains must be one design over the {len(axes)} task axes ({', '.join(axes)}); "
                               f"got {gains.Kp.shape[0]} design(s) of {gains.Kp.shape[1]} axes")
        return gains
    if not isinstance(gains, Mapping):
        raise InvalidType(f"gains must be a Gains or a mapping of task axis to {{Kp, Kd, Ki}} (got {type(gains).__name__})")
    missing = [(a, g) for a in axes for g in GAIN_FAMILIES if not isinstance(gains.get(a), Mapping) or g not in gains[a]]
    if missing:
        raise InvalidValue(f"gains has no {missing[0][1]} for task axis {missing[0][0]!r} (axes: {', '.join(axes)})")
    extra = [(a, g) for a in axes for g in gains[a] if g not in GAIN_FAMILIES]
    if extra:
        raise InvalidValue(f"gains names {extra[0][1]!r} for task axis {extra[0][0]!r}, which is not a gain "
                           f"({', '.join(GAIN_FAMILIES)}){nearest(str(extra[0][1]), GAIN_FAMILIES)}")
    unknown = sorted(set(gains) - set(axes))
    if unknown:
        raise InvalidValue(f"gains names {unknown[0]!r}, which is not a task axis ({', '.join(axes)})")
    return Gains.of(*([gains[a][g] for a in axes] for g in GAIN_FAMILIES), m=len(axes))


def robustness(gains: Gains | Mapping[str, Mapping[str, float]], *, simulator: BoundLoop, spread: float = 0.1,
               samples: int = 200, seed: int = 0) -> RobustnessResult:
    """Seeded Monte Carlo of ACCTC: each sample scales every mass, length and stiffness of the
    controller's model by a factor drawn from U(1 - spread, 1 + spread), the plant exact.

    Parameters
    ----------
    gains : Gains or mapping of str to mapping
        One design: a :class:`~oscarm.experiment.Gains` of one row, or Kp, Kd, Ki per task axis.
    simulator : BoundLoop
        The kernel, experiment (its ``model_error`` is replaced by the draws) and plant.
    spread : float
        Half-width of the factors' distribution, in [0, 1).
    samples : int
        Number of draws.
    seed : int
        Seed: sample i draws from ``numpy.random.default_rng([seed, i])``
        (:func:`oscarm.tuning.study.montecarlo_factors`), so sample i does not depend on how
        many are drawn.

    Returns
    -------
    RobustnessResult
    """
    from dataclasses import replace

    sim = simulator
    sim.loop.require_parametric("robustness draws the controller's model per sample")
    if not (0 <= spread < 1):
        raise InvalidValue(f"spread must be in [0, 1) (got {spread!r})")
    if samples < 1:
        raise InvalidValue(f"samples must be >= 1 (got {samples!r})")
    names = tuple(sim.parameter_names)
    kinds = sim.parameter_kinds
    scaled = np.array([kinds[n] in UNCERTAIN_KINDS for n in names])
    factors = np.ones((samples, len(names)))
    # The stream of oscarm.tuning.study's Monte Carlo: sample i from default_rng([seed, i]).
    factors[:, scaled] = montecarlo_factors(seed, spread, int(scaled.sum()), 0, samples)
    axes = tuple(sim.task_axes)
    G = _one_design(gains, axes)
    p = np.asarray(sim.p_plant)
    # The controller's model is a run-time input of the kernel: all samples run as one batch.
    base = sim.with_experiment(replace(sim.experiment, model_error={}))
    run = base.run(Gains(np.repeat(G.Kp, samples, 0), np.repeat(G.Kd, samples, 0), np.repeat(G.Ki, samples, 0)),
                   store_trajectories=False, p_ctrl=p[None, :] * factors)
    rms = run.metrics["rms"]
    diverged = run.metrics["diverged"]
    ok = ~diverged

    def stats(values):
        if values.size == 0:  # every sample diverged
            return {"mean": None, "p95": None, "max": None}
        return {"mean": float(np.mean(values)), "p95": float(np.percentile(values, 95)), "max": float(np.max(values))}

    return RobustnessResult({axis: stats(rms[ok, a]) for a, axis in enumerate(axes)}, int(diverged.sum()), samples,
                            spread, seed, tuple(n for n, s in zip(names, scaled) if s))
