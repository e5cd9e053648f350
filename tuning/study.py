"""Studies bigger than one batch: gain grids and Monte Carlo of model error, in chunks of designs.

A study is a *plan* (what design ``i`` is: its gains and, for a Monte Carlo, the factors of the
controller's model) and a chunk runner (:func:`run_chunk`: designs ``start <= i < stop`` through
the batched compiled loop, metrics only, as named columns). Design ``i`` depends on ``i`` alone,
never on the chunking: a grid numbers its designs in C order of (Kp, Kd, Ki), Ki fastest; a
Monte Carlo draws design ``i``'s factors from ``numpy.random.default_rng([seed, i])``. So any
split of the designs into chunks, run in any order on any worker, gives the same rows, and a
study can be resumed chunk by chunk. (Issue 12 builds the Parquet output, the verbs and the Dask
scheduling on this; :func:`oscarm.tuning.search.robustness` already draws from the same
stream.)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

import oscarm.checks as checks
from oscarm.errors import InvalidValue
from oscarm.experiment import DEFAULT_GAINS, Gains, routh_stable
from oscarm.runtime.simulation import BoundLoop
from oscarm.tuning.sweeps import GAIN_FAMILIES

#: The parameter kinds a Monte Carlo of model error scales.
UNCERTAIN_KINDS = ("mass", "length", "stiffness")
#: The per-axis metrics of a study's rows (m, s, 1, m).
AXIS_METRICS = ("rms", "settling_time", "overshoot", "steady_state_error")


def gain_values(lo: float, hi: float, n: int, *, log: bool = False, what: str = "gain") -> np.ndarray:
    """``n`` values from ``lo`` to ``hi`` (both included), evenly or log-evenly spaced.

    Parameters
    ----------
    lo, hi : float
        The first and last value (``lo <= hi``; ``lo = hi`` needs ``n = 1``).
    n : int
        How many, >= 1.
    log : bool, default False
        Geometric spacing (needs ``lo > 0``).
    what : str
        The gain's name, for the error message.

    Returns
    -------
    ndarray, shape (n,)
    """
    lo, hi = checks.number(lo, f"{what} LO"), checks.number(hi, f"{what} HI")
    n = checks.integer(n, f"{what} N", minimum=1)
    if hi < lo or (hi == lo and n > 1):
        raise InvalidValue(f"{what} {lo:g}:{hi:g}:{n} is {'decreasing' if hi < lo else 'empty'}: LO < HI (or LO = HI "
                           "with N = 1)")
    if log:
        if lo <= 0:
            raise InvalidValue(f"{what} {lo:g}:{hi:g}:{n}: log spacing needs LO > 0")
        return np.geomspace(lo, hi, n) if n > 1 else np.array([lo])
    return np.linspace(lo, hi, n) if n > 1 else np.array([lo])


def montecarlo_factors(seed: int, spread: float, n_scaled: int, start: int, stop: int) -> np.ndarray:
    """The factors of designs ``start .. stop - 1``: design ``i`` draws its ``n_scaled`` factors
    from U(1 - spread, 1 + spread) with ``numpy.random.default_rng([seed, i])``.

    Returns
    -------
    ndarray, shape (stop - start, n_scaled)
    """
    out = np.empty((stop - start, n_scaled))
    for k, i in enumerate(range(start, stop)):
        out[k] = np.random.default_rng([seed, i]).uniform(1 - spread, 1 + spread, n_scaled)
    return out


@dataclass(frozen=True)
class GridPlan:
    """Every (Kp, Kd, Ki) of three value lists, the same on each of ``axes``, the other task
    axes at :data:`~oscarm.experiment.DEFAULT_GAINS`; design ``i`` is the C-order index of
    (Kp, Kd, Ki), Ki fastest."""

    kp: tuple[float, ...]
    kd: tuple[float, ...]
    ki: tuple[float, ...]
    axes: tuple[str, ...]
    task_axes: tuple[str, ...]

    def __post_init__(self):
        for name in ("kp", "kd", "ki"):
            values = tuple(checks.number(x, name) for x in getattr(self, name))
            if not values:
                raise InvalidValue(f"the grid has no {name} values")
            object.__setattr__(self, name, values)
        if not self.axes or len(set(self.axes)) != len(self.axes):
            raise InvalidValue(f"a grid varies one or more distinct task axes (got {list(self.axes)})")
        for axis in self.axes:
            checks.choice(axis, self.task_axes, "axis")

    @property
    def designs(self) -> int:
        return len(self.kp) * len(self.kd) * len(self.ki)

    def gains(self, start: int, stop: int) -> Gains:
        """Designs ``start .. stop - 1``, one row each."""
        i = np.arange(start, stop)
        ip, id_, ii = np.unravel_index(i, (len(self.kp), len(self.kd), len(self.ki)))
        m = len(self.task_axes)
        G = {g: np.full((i.size, m), DEFAULT_GAINS[g]) for g in GAIN_FAMILIES}
        for axis in self.axes:
            a = self.task_axes.index(axis)
            G["Kp"][:, a], G["Kd"][:, a], G["Ki"][:, a] = (np.asarray(v)[k] for v, k in
                                                          ((self.kp, ip), (self.kd, id_), (self.ki, ii)))
        return Gains(G["Kp"], G["Kd"], G["Ki"])


@dataclass(frozen=True)
class MonteCarloPlan:
    """One gain design; design ``i``'s controller model scaled by :func:`montecarlo_factors`
    on every parameter of an :data:`UNCERTAIN_KINDS` kind (the plant exact)."""

    samples: int
    spread: float
    seed: int
    gains: Gains
    scaled: tuple[str, ...] = field(default=())

    def __post_init__(self):
        checks.integer(self.samples, "samples", minimum=1)
        spread = checks.number(self.spread, "spread")
        if not 0 < spread < 1:
            raise InvalidValue(f"spread must be in (0, 1) (got {spread:g})")
        checks.integer(self.seed, "seed", minimum=0)
        if self.gains.n != 1:
            raise InvalidValue(f"a Monte Carlo runs one gain design (got {self.gains.n})")

    @property
    def designs(self) -> int:
        return self.samples


def run_chunk(plan: GridPlan | MonteCarloPlan, simulator: BoundLoop, start: int, stop: int) -> dict[str, np.ndarray]:
    """Designs ``start <= i < stop`` of ``plan`` as named columns (one row each).

    Columns: ``design``; the gains per task axis (``Kp_x``, ``Kd_x``, ``Ki_x``, ...); for a Monte
    Carlo the factor of every scaled parameter (``f_m1``, ...); every per-axis metric
    (``rms_x``, ...: m, s, 1, m), ``base_rms``, ``base_peak`` (m), ``effort_rms_<joint>``
    (N or N m), ``routh_stable``, ``diverged``, ``diverged_at`` (s) and ``diverged_reason``.
    Metrics are NaN (and ``diverged_at`` NaN, ``diverged_reason`` "") where Eq. 22 is violated
    (such designs are not run) or the design diverged.

    Parameters
    ----------
    plan : GridPlan or MonteCarloPlan
    simulator : BoundLoop
        The kernel, experiment and plant.
    start, stop : int
        ``0 <= start < stop <= plan.designs``.

    Returns
    -------
    dict of str to ndarray, each of shape (stop - start,)
    """
    if not 0 <= start < stop <= plan.designs:
        raise InvalidValue(f"chunk {start}:{stop} is not within the study's {plan.designs} designs")
    sim, n = simulator, stop - start
    axes, joints = tuple(sim.task_axes), tuple(sim.loop.joint_names)
    columns: dict[str, np.ndarray] = {"design": np.arange(start, stop, dtype=np.int64)}
    p_ctrl = None
    if isinstance(plan, MonteCarloPlan):
        if not sim.loop.parametric:
            raise InvalidValue("a Monte Carlo draws the controller's model per design, which needs a parametric kernel; "
                               "this one is baked (the model's parameters enter non-affinely)")
        gains = Gains(*(np.repeat(getattr(plan.gains, g), n, axis=0) for g in GAIN_FAMILIES))
        names = tuple(sim.parameter_names)
        scaled = np.array([n_ in plan.scaled for n_ in names])
        draws = montecarlo_factors(plan.seed, plan.spread, int(scaled.sum()), start, stop)
        factors = np.ones((n, len(names)))
        factors[:, scaled] = draws
        p_ctrl = np.asarray(sim.p_plant)[None, :] * factors
    else:
        gains = plan.gains(start, stop)
    for g in GAIN_FAMILIES:
        for a, axis in enumerate(axes):
            columns[f"{g}_{axis}"] = getattr(gains, g)[:, a].copy()
    if p_ctrl is not None:
        for k, name in enumerate(names):
            if scaled[k]:
                columns[f"f_{name}"] = factors[:, k]
    stable = routh_stable(gains.Kp, gains.Kd, gains.Ki).all(axis=1)
    metrics = {f"{name}_{axis}": np.full(n, np.nan) for name in AXIS_METRICS for axis in axes}
    metrics.update({"base_rms": np.full(n, np.nan), "base_peak": np.full(n, np.nan)})
    metrics.update({f"effort_rms_{joint}": np.full(n, np.nan) for joint in joints})
    diverged, diverged_at = np.zeros(n, bool), np.full(n, np.nan)
    reason = np.full(n, "", dtype=object)
    if stable.any():
        from dataclasses import replace

        base = sim.with_experiment(replace(sim.experiment, model_error={})) if p_ctrl is not None else sim
        run = base.run(Gains(gains.Kp[stable], gains.Kd[stable], gains.Ki[stable]), store_trajectories=False,
                       **({"p_ctrl": p_ctrl[stable]} if p_ctrl is not None else {}))
        m = run.metrics
        ok = ~m["diverged"]
        rows = np.flatnonzero(stable)
        for name in AXIS_METRICS:
            for a, axis in enumerate(axes):
                metrics[f"{name}_{axis}"][rows] = np.where(ok, m[name][:, a], np.nan)
        for name in ("base_rms", "base_peak"):
            metrics[name][rows] = np.where(ok, m[name], np.nan)
        for j, joint in enumerate(joints):
            metrics[f"effort_rms_{joint}"][rows] = np.where(ok, m["effort_rms"][:, j], np.nan)
        diverged[rows] = m["diverged"]
        diverged_at[rows] = m["diverged_at"]
        reason[rows] = np.where(m["diverged"], m["diverged_reason"], "")
    columns.update(metrics)
    columns.update({"routh_stable": stable, "diverged": diverged, "diverged_at": diverged_at,
                    "diverged_reason": reason.astype(str)})
    return columns


def concatenate(chunks: list[Mapping[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Chunks' columns joined in design order."""
    chunks = sorted(chunks, key=lambda c: int(c["design"][0]))
    return {name: np.concatenate([c[name] for c in chunks]) for name in chunks[0]}
