"""The parameter modification process of Fig. 7, automated, and the Ziegler-Nichols baseline.

Fig. 7: tune the gain with the highest grey relational grade first, then the next, each by a
one-dimensional search, the X axis first, then Y. Here each search evaluates a log-spaced range
of values in one batched call of the compiled closed loop (metrics only), keeps the other gains
fixed, skips values that violate Eq. 22 (or whose sampled loop fails Jury's test), and takes
the value of least RMS error (Eq. 24) among the designs that did not diverge; settling time and
steady-state error are reported beside it, as Section 5.2 does. The grey ranking comes from the
Tables 1-2 sweep on the same axis. With several responses (``responses``: RMS, settling time,
overshoot, ...), each search instead grades its candidates in the range form
(:func:`oscarm.tuning.grey.multi_response_grades`) and keeps the one of largest grade g_j, and
the ranking's sweep grades the same responses.

The process returns the final gains of every task axis (an axis not tuned keeps the gains it
was held at), so they can always be run and compared as one design.

Ziegler-Nichols (Eq. 31) with the paper's k_u = 3.43 and t_u = 2.88: k_c = 0.6 k_u,
T_i = 0.5 t_u, T_d = 0.125 t_u, the derivative on the measurement filtered by
1/(1 + s T_d/N), N = 10. On the CCTC outer loop the plant is a double integrator, e'' = -u, so
an ultimate gain does not exist (proportional control oscillates at every gain without ever
reaching a stability limit); the paper's values are used as given. In parallel form they are
Kp = 2.06, Ki = 1.43, Kd = 0.74: inside Eq. 22 (1.43 < 1.52), but very lightly damped.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np

from oscarm.errors import InvalidValue, warn
from oscarm.experiment import Gains, routh_stable, ziegler_nichols
from oscarm.records import FrozenDict, finite_or_none, freeze, jsonable
from oscarm.runtime.simulation import BoundLoop, check_substeps

#: The paper's X-axis sequence of Section 5.2 (Kp, Kd, Ki after each step).
PAPER_SEQUENCE_X = [(50, 60, 70), (50, 15, 70), (65, 15, 70), (65, 15, 0.1)]
PAPER_SEQUENCE_Y = [(50, 60, 70), (50, 20, 70), (100, 20, 70), (100, 20, 0.2)]
GAIN_NAMES = ("Kp", "Kd", "Ki")
#: The horizon of the Ziegler-Nichols comparison, s: long enough to show that the lightly damped
#: ZN loop does not settle where the grey-tuned one has long since.
ZN_HORIZON = 20.0


@dataclass(frozen=True)
class ProcessPlan:
    """Fig. 7's process as :func:`modification_process` runs it by default: the one place its
    start, axis order and search are defined, which the report's flowchart also draws.

    Attributes
    ----------
    start : (float, float, float)
        Kp, Kd, Ki on every axis before tuning (the paper's 50, 60, 70).
    axes : tuple of str
        Axes in tuning order (X, then Y).
    gain_range : (float, float)
        Bounds of each 1-D search, in the gain's units.
    points : int
        Log-spaced values per search (the current value is a candidate too).
    """

    start: tuple[float, float, float] = (50.0, 60.0, 70.0)
    axes: tuple[str, ...] = ("x", "y")
    gain_range: tuple[float, float] = (0.1, 200.0)
    points: int = 41

    def boxes(self, order: Mapping[str, list[str]], objective: str = "least RMS error (Eq. 24)") -> list[tuple[str, str]]:
        """The flowchart's boxes, top to bottom: (kind, text), kind ``"terminal"``, ``"process"``
        or ``"decision"``; ``order`` is the grey order of the gains per axis (the sweep's ranks)."""
        lo, hi = self.gain_range
        out = [("terminal", f"start: (Kp, Kd, Ki) = ({', '.join(f'{g:g}' for g in self.start)}) on every axis"),
               ("process", "sweep the Kp, Kd, Ki families on each axis (Tables 1-2); rank them by Gamma (Eq. 29)")]
        for axis in self.axes:
            for k, gain in enumerate(order[axis]):
                out.append(("process", f"axis {axis}, rank {k + 1}: tune {gain}, {self.points} log-spaced values in "
                                       f"[{lo:g}, {hi:g}] and the current one; skip unstable designs; keep the "
                                       f"{objective}"))
            out.append(("decision", f"axis {axis} done: " + ("next axis" if axis != self.axes[-1] else "all axes tuned")))
        out.append(("terminal", "final gains per axis (Fig. 8; against Ziegler-Nichols in Fig. 9)"))
        return out


#: The paper's process (Fig. 7).
FIG7 = ProcessPlan()


@dataclass(frozen=True)
class Step:
    """One step of the modification process: the gain tuned and the axis's metrics after it."""

    axis: str
    tuned: str | None
    gains: Mapping[str, float]
    rms: float
    settling_time: float | None
    steady_state_error: float
    overshoot: float | None

    def __post_init__(self):
        object.__setattr__(self, "gains", FrozenDict(self.gains))

    def as_dict(self) -> dict:
        """JSON-able, the keys of ``oscarm tune --json``'s steps."""
        return {"axis": self.axis, "tuned": self.tuned, "gains": dict(self.gains), "rms": self.rms,
                "settling_time": self.settling_time, "steady_state_error": self.steady_state_error,
                "overshoot": self.overshoot}


@dataclass(frozen=True)
class Modification:
    """The whole process: the steps, the order used per axis, the final gains of every axis.

    Attributes
    ----------
    steps : tuple of Step
    order : mapping of str to tuple of str
        The gains in tuning order, per tuned axis.
    final : mapping of str to mapping
        Kp, Kd, Ki of every task axis after the process; an axis not tuned keeps the start
        gains it was held at.
    tuned_axes : tuple of str
    search : mapping
        The 1-D search's range, points and objective.
    provenance : mapping
        What it ran (:func:`oscarm.tuning.sweeps.run_provenance`): the experiment, the kernel,
        the plant's parameters, versions and build.
    """

    steps: tuple[Step, ...]
    order: Mapping[str, tuple[str, ...]]
    final: Mapping[str, Mapping[str, float]]
    tuned_axes: tuple[str, ...] = ()
    search: Mapping = FrozenDict()
    provenance: Mapping = FrozenDict()

    def __post_init__(self):
        object.__setattr__(self, "steps", tuple(self.steps))
        for name in ("order", "final", "search", "provenance"):
            object.__setattr__(self, name, freeze(jsonable(getattr(self, name))))
        object.__setattr__(self, "tuned_axes", tuple(self.tuned_axes))

    def final_gains(self, task_axes) -> Gains:
        """The final gains as one design over ``task_axes`` (in that order)."""
        return Gains.of(*([self.final[a][g] for a in task_axes] for g in GAIN_NAMES), m=len(task_axes))

    def as_dict(self) -> dict:
        """JSON-able, the keys of ``oscarm tune --json`` and results.json: ``steps``, ``order``,
        ``final``, ``search``, ``provenance``."""
        return {"steps": [s.as_dict() for s in self.steps], "order": jsonable(self.order),
                "final": jsonable(self.final), "search": jsonable(self.search), "provenance": jsonable(self.provenance)}


def _metrics(result, i, a):
    m = result.metrics
    return (float(m["rms"][i, a]), finite_or_none(m["settling_time"][i, a]), float(m["steady_state_error"][i, a]),
            finite_or_none(m["overshoot"][i, a]))


def modification_process(start=FIG7.start, axes=FIG7.axes, *, simulator: BoundLoop,
                         order: Mapping[str, list[str]] | None = None, gain_range=FIG7.gain_range,
                         points: int = FIG7.points, responses=None, weights=None,
                         warn_at_range_top: bool = True) -> Modification:
    """Run Fig. 7's process from ``start`` = (Kp, Kd, Ki) on every axis.

    Parameters
    ----------
    start : (float, float, float), or mapping of str to (float, float, float)
        Initial Kp, Kd, Ki, the same on every axis (the paper starts from (50, 60, 70)), or one
        triple per task axis by name (every axis of the simulator: an axis not tuned keeps its
        own, e.g. the X gains while Y is tuned).
    axes : sequence of str
        Axes in tuning order (X first, then Y).
    simulator : BoundLoop
        The kernel, experiment and plant to tune on (an :class:`oscarm.simulation.Simulator`,
        or :meth:`oscarm.runtime.ClosedLoop.bind` of a loaded kernel).
    order : dict of str to list of str, optional
        Gain order per axis; default from the grey ranking of :func:`oscarm.tuning.sweeps.sweep`.
    gain_range : (float, float)
        Bounds of the log-spaced 1-D search, in the gain's units.
    points : int
        Values per search.
    responses : sequence of str, optional
        What a search minimises: the RMS error alone (default, the paper's process), or the
        grade over several responses (:data:`oscarm.tuning.grey.RESPONSES`).
    weights : sequence of float, optional
        One per response (normalised; default equal).
    warn_at_range_top : bool, default True
        Warn when a search ends at the top of ``gain_range`` (a larger value may do better).
        The reproduction, which runs Fig. 7's own range and shows the gains, passes False.

    Returns
    -------
    Modification
    """
    from oscarm.tuning.grey import multi_response_grades
    from oscarm.tuning.sweeps import design_responses, grading, refuse_zn, run_provenance, sweep

    responses, weights, _ = grading(responses, weights, None)

    sim = simulator
    refuse_zn(sim.experiment, "tune")
    check_substeps(sim.experiment, allow_large=None)
    task_axes = tuple(sim.task_axes)
    for axis in axes:
        if axis not in task_axes:
            raise InvalidValue(f"unknown axis {axis!r} (one of {', '.join(task_axes)})")
    lo, hi = gain_range
    if not (np.isfinite(lo) and np.isfinite(hi) and 0 < lo < hi) or points < 2:
        raise InvalidValue(f"the search range (gain_range, tune --gain-range LO:HI) must be finite with 0 < LO < HI, "
                           f"and at least 2 points (got [{lo:g}, {hi:g}], {points} points)")
    m = len(task_axes)
    if isinstance(start, Mapping):
        missing = [a for a in task_axes if a not in start]
        if missing or set(start) - set(task_axes):
            raise InvalidValue(f"start needs one (Kp, Kd, Ki) per task axis ({', '.join(task_axes)}), got "
                               f"{', '.join(start) or 'none'}")
        gains = {g: np.array([float(start[a][k]) for a in task_axes]) for k, g in enumerate(GAIN_NAMES)}
    else:
        gains = {g: np.full(m, float(v)) for g, v in zip(GAIN_NAMES, start)}
    Gains.of(gains["Kp"], gains["Kd"], gains["Ki"], m).check()
    if order is None:
        order = {}
        for axis in axes:
            table = sweep(axis, simulator=sim, responses=responses, weights=weights)
            order[axis] = sorted(table.rank, key=table.rank.get)
    values = np.geomspace(lo, hi, points)
    steps: list[Step] = []
    at_edge: list[str] = []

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
            stable = routh_stable(batch["Kp"][:, a], batch["Kd"][:, a], batch["Ki"][:, a]) & sim.stability(
                Gains(*[np.ascontiguousarray(batch[g]) for g in GAIN_NAMES])).designs_stable
            result = evaluate({g: v[stable] for g, v in batch.items()})
            rms = np.where(result.metrics["diverged"], np.inf, result.metrics["rms"][:, a])
            if not np.isfinite(rms).any():
                raise InvalidValue(f"every value of {gain} on axis {axis} diverged")
            if responses == ("rms",) or np.isfinite(rms).sum() < 2:
                best = int(np.argmin(rms))
            else:  # the candidates as one family, graded in the range form
                rows = design_responses(sim, result, a, responses)
                graded = multi_response_grades({gain: rows}, responses, weights,
                                               gains={gain: [{gain: float(v)} for v in candidates[stable]]})
                best = int(np.nanargmax([d.grade for d in graded.families[gain]]))
            gains[gain][a] = candidates[stable][best]
            if gains[gain][a] == hi:  # more of it might do better (at lo, a gain is near 0: little to gain below)
                at_edge.append(f"{gain} = {gains[gain][a]:g} on {axis}")
            steps.append(Step(axis, gain, {g: float(gains[g][a]) for g in GAIN_NAMES}, *_metrics(result, best, a)))
    if at_edge and warn_at_range_top:
        warn(f"the search stopped at the top of its range [{lo:g}, {hi:g}] for {', '.join(at_edge)}: a larger value may "
             "do better; widen the range (tune --gain-range LO:HI, gain_range=) to tell")
    final = {axis: {g: float(gains[g][task_axes.index(axis)]) for g in GAIN_NAMES} for axis in task_axes}
    return Modification(steps, {k: list(v) for k, v in order.items() if k in axes}, final, tuple(axes),
                        {"range": [lo, hi], "points": points,
                         "objective": "RMS error (Eq. 24)" if responses == ("rms",) else
                         "largest grey grade (range form) over " + ", ".join(
                             f"{r} ({w:.3g})" for r, w in zip(responses, weights))}, run_provenance(sim))


@dataclass(frozen=True)
class ZNComparison:
    """The ZN outer loop (Eq. 31) against grey-tuned gains, over one horizon.

    Attributes
    ----------
    settings : mapping
        Eq. 31's k_c, T_i, T_d and their parallel-form Kp, Ki, Kd (:func:`ziegler_nichols`).
    N : float
        The derivative filter's constant.
    zn_metrics, grey_metrics : mapping
        :meth:`SimulationResult.summary` of each run.
    grey_gains : mapping
        Kp, Kd, Ki per axis of the grey-tuned run.
    horizon : float
        Simulated time, s.
    zn_stability : mapping
        The ZN loop's nominal stability (:mod:`oscarm.stability`): ``stable`` (Jury's test when
        sampled, Routh's and RK4's at dt when continuous), ``test``, ``radius`` (spectral radius,
        or the largest pole's real part) and ``rk4_growth`` (continuous: the largest factor one
        RK4 step multiplies a mode by; None when sampled). A setting that fails it is still run,
        and its divergence reported: the comparison is of the paper's given settings.
    """

    settings: Mapping[str, float]
    N: float
    zn_metrics: Mapping
    grey_gains: Mapping
    grey_metrics: Mapping
    horizon: float
    zn_stability: Mapping = None

    def __post_init__(self):
        for name in ("settings", "zn_metrics", "grey_gains", "grey_metrics", "zn_stability"):
            object.__setattr__(self, name, freeze(jsonable(getattr(self, name) or {})))


    def as_dict(self) -> dict:
        """JSON-able: ``{"ziegler_nichols": {settings, N, metrics}, "grey": {gains, metrics}, "horizon"}``."""
        return {"ziegler_nichols": {"settings": jsonable(self.settings), "N": self.N, "metrics": jsonable(self.zn_metrics),
                                    "stability": jsonable(self.zn_stability)},
                "grey": {"gains": jsonable(self.grey_gains), "metrics": jsonable(self.grey_metrics)},
                "horizon": self.horizon}


def zn_comparison(tuned: Mapping[str, Mapping[str, float]], *, simulator: BoundLoop, zn_simulator: BoundLoop) -> ZNComparison:
    """Simulate the ZN outer loop (Eq. 31) and the grey-tuned PID over the same horizon.

    Parameters
    ----------
    tuned : mapping of str to mapping
        Kp, Kd, Ki per task axis (every axis of the simulator, e.g. :attr:`Modification.final`).
    simulator : BoundLoop
        Runs the grey-tuned gains (a CCTC experiment).
    zn_simulator : BoundLoop
        Runs the ZN controller (``controller = "zn"``; its ``zn_ku``, ``zn_tu``, ``zn_N`` are the
        settings compared) with the same horizon and sampling as ``simulator``.

    Returns
    -------
    ZNComparison
        Metrics per controller and axis (settling time None if it never settles).
    """
    zx, gx = zn_simulator.experiment, simulator.experiment
    if zx.controller != "zn":
        raise InvalidValue("zn_simulator must run controller = 'zn'")
    if (zx.horizon, zx.T) != (gx.horizon, gx.T):
        raise InvalidValue(f"compare over one horizon and period: ZN runs {zx.horizon:g} s at T = {zx.T:g} s, "
                          f"the grey-tuned gains {gx.horizon:g} s at T = {gx.T:g} s")
    axes = tuple(simulator.task_axes)
    missing = [a for a in axes if a not in tuned]
    if missing:
        raise InvalidValue(f"tuned gains are missing for axis {', '.join(missing)}")
    verdict = zn_simulator.stability()
    zn = zn_simulator.run(allow_unstable=True)  # the given settings, run and judged
    gains = Gains.of(*([tuned[a][g] for a in axes] for g in GAIN_NAMES), m=len(axes))
    grey = simulator.run(gains, allow_unstable=True)
    return ZNComparison(ziegler_nichols(zx.zn_ku, zx.zn_tu), zx.zn_N, zn.summary(), {a: dict(tuned[a]) for a in axes},
                        grey.summary(), zx.horizon, {"stable": bool(verdict.stable.all()), "test": verdict.test,
                                                     "radius": float(verdict.radius.max()),
                                                     "rk4_growth": None if verdict.rk4_growth is None
                                                     else float(verdict.rk4_growth.max())})
