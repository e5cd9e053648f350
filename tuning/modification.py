"""The parameter modification process of Fig. 7, automated, and the Ziegler-Nichols baseline.

Fig. 7: tune the gain with the highest grey relational grade first, then the next, each by a
one-dimensional search, the X axis first, then Y. Here each search evaluates a log-spaced range
of values in one batched call of the compiled closed loop (metrics only), keeps the other gains
fixed, skips values that violate Eq. 22, and takes the value of least RMS error (Eq. 24) among
the designs that did not diverge; settling time and steady-state error are reported beside it,
as Section 5.2 does. The grey ranking comes from the Tables 1-2 sweep on the same axis.

Ziegler-Nichols (Eq. 31) with the paper's k_u = 3.43 and t_u = 2.88: k_c = 0.6 k_u,
T_i = 0.5 t_u, T_d = 0.125 t_u, the derivative on the measurement filtered by
1/(1 + s T_d/N), N = 10. On the CCTC outer loop the plant is a double integrator, e'' = -u, so
an ultimate gain does not exist (proportional control oscillates at every gain without ever
reaching a stability limit); the paper's values are used as given. In parallel form they are
Kp = 2.06, Ki = 1.43, Kd = 0.74: inside Eq. 22 (1.43 < 1.52), but very lightly damped.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from oscarm.errors import OscarmError
from oscarm.runtime.experiment import Experiment, Gains, ziegler_nichols
from oscarm.runtime.simulation import finite_or_none

#: The paper's X-axis sequence of Section 5.2 (Kp, Kd, Ki after each step).
PAPER_SEQUENCE_X = [(50, 60, 70), (50, 15, 70), (65, 15, 70), (65, 15, 0.1)]
PAPER_SEQUENCE_Y = [(50, 60, 70), (50, 20, 70), (100, 20, 70), (100, 20, 0.2)]
GAIN_NAMES = ("Kp", "Kd", "Ki")


@dataclass
class Step:
    """One step of the modification process: the gain tuned and the axis's metrics after it."""

    axis: str
    tuned: str | None
    gains: dict
    rms: float
    settling_time: float | None
    steady_state_error: float
    overshoot: float | None

    def as_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass
class Modification:
    """The whole process: steps per axis, the order used, the final gains per axis."""

    steps: list[Step]
    order: dict[str, list[str]]
    final: dict[str, dict]
    search: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {"steps": [s.as_dict() for s in self.steps], "order": self.order, "final": self.final,
                "search": self.search}


def _metrics(result, i, a):
    m = result.metrics
    return (float(m["rms"][i, a]), finite_or_none(m["settling_time"][i, a]), float(m["steady_state_error"][i, a]),
            finite_or_none(m["overshoot"][i, a]))


def modification_process(start=(50.0, 60.0, 70.0), axes=("x", "y"), experiment: Experiment | None = None, *,
                         order: dict[str, list[str]] | None = None, gain_range=(0.1, 200.0), points: int = 41,
                         simulator=None) -> Modification:
    """Run Fig. 7's process from ``start`` = (Kp, Kd, Ki) on every axis.

    Parameters
    ----------
    start : (float, float, float)
        Initial Kp, Kd, Ki, the same on every axis (the paper starts from (50, 60, 70)).
    axes : sequence of str
        Axes in tuning order (X first, then Y).
    experiment : Experiment, optional
        The reference experiment (default ``Experiment()``).
    order : dict of str to list of str, optional
        Gain order per axis; default from the grey ranking of :func:`oscarm.tuning.sweeps.sweep`.
    gain_range : (float, float)
        Bounds of the log-spaced 1-D search, in the gain's units.
    points : int
        Values per search.
    simulator : Simulator, optional
        Reuse a prepared simulator (its experiment wins over ``experiment``).

    Returns
    -------
    Modification
    """
    from oscarm.runtime.simulation import Simulator
    from oscarm.tuning.sweeps import sweep

    sim = simulator or Simulator(experiment)
    task_axes = tuple(sim.description.params.task_axes)
    for axis in axes:
        if axis not in task_axes:
            raise OscarmError(f"unknown axis {axis!r} (one of {', '.join(task_axes)})")
    lo, hi = gain_range
    if not (0 < lo < hi) or points < 2:
        raise OscarmError("the search range must be 0 < low < high with at least 2 points")
    m = len(task_axes)
    gains = {g: np.full(m, float(v)) for g, v in zip(GAIN_NAMES, start)}
    Gains.of(gains["Kp"], gains["Kd"], gains["Ki"], m).check()
    if order is None:
        order = {}
        for axis in axes:
            table = sweep(axis, simulator=sim)
            order[axis] = sorted(table.rank, key=table.rank.get)
    values = np.geomspace(lo, hi, points)
    steps: list[Step] = []

    def evaluate(batch):
        return sim.run(Gains(*[np.ascontiguousarray(batch[g]) for g in GAIN_NAMES]), store_trajectories=False,
                       allow_unstable=True)

    for axis in axes:
        a = task_axes.index(axis)
        current = {g: gains[g][None, :] for g in GAIN_NAMES}
        first = evaluate(current)
        steps.append(Step(axis, None, {g: float(gains[g][a]) for g in GAIN_NAMES}, *_metrics(first, 0, a)))
        for gain in order[axis]:
            # The current value is a candidate too, so no step can make the objective worse.
            candidates = np.unique(np.append(values, gains[gain][a]))
            batch = {g: np.repeat(gains[g][None, :], len(candidates), axis=0) for g in GAIN_NAMES}
            batch[gain][:, a] = candidates
            stable = (batch["Kp"][:, a] > 0) & (batch["Kd"][:, a] > 0) & (batch["Ki"][:, a] < batch["Kd"][:, a] * batch["Kp"][:, a])
            result = evaluate({g: v[stable] for g, v in batch.items()})
            rms = np.where(result.metrics["diverged"], np.inf, result.metrics["rms"][:, a])
            if not np.isfinite(rms).any():
                raise OscarmError(f"every value of {gain} on axis {axis} diverged")
            best = int(np.argmin(rms))
            gains[gain][a] = candidates[stable][best]
            steps.append(Step(axis, gain, {g: float(gains[g][a]) for g in GAIN_NAMES}, *_metrics(result, best, a)))
    final = {axis: {g: float(gains[g][task_axes.index(axis)]) for g in GAIN_NAMES} for axis in axes}
    return Modification(steps, {k: list(v) for k, v in order.items()}, final,
                        {"range": [lo, hi], "points": points, "objective": "RMS error (Eq. 24)"})


def zn_comparison(tuned: dict[str, dict], experiment: Experiment | None = None, *, ku: float = 3.43,
                  tu: float = 2.88, N: float = 10.0, horizon: float = 20.0) -> dict:
    """Simulate the ZN outer loop (Eq. 31) and the grey-tuned PID over ``horizon`` seconds.

    Returns metrics per controller and axis (settling time None if it never settles).
    """
    from dataclasses import replace

    from oscarm.runtime.simulation import simulate

    base = replace(experiment or Experiment(), horizon=horizon)
    zn = simulate(replace(base, controller="zn", zn_ku=ku, zn_tu=tu, zn_N=N))
    axes = list(tuned)
    gains = Gains.of([tuned[a]["Kp"] for a in axes], [tuned[a]["Kd"] for a in axes], [tuned[a]["Ki"] for a in axes], len(axes))
    grey = simulate(base, gains, allow_unstable=True)
    return {"ziegler_nichols": {"settings": ziegler_nichols(ku, tu), "N": N, "metrics": zn.summary()},
            "grey": {"gains": tuned, "metrics": grey.summary()}, "horizon": horizon}
