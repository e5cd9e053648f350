"""Closed-loop simulation of CCTC (Eq. 19), ACCTC (Eq. 20) and the ZN PID (Eq. 31), compiled.

:func:`simulate` runs an :class:`~oscarm.runtime.experiment.Experiment` for a batch of gain
designs (and, optionally, one plant parameter set per design) in generated C: controller, plant,
RK4 and the loop over samples are one compiled function, run over the designs on all cores.
It returns a :class:`SimulationResult` with the trajectories (or only the metrics) as numpy
arrays in SI units.

Metrics per task axis (Section 5): RMS error over the samples k = 1..N (Eq. 24, m); the 2 %
settling time (s; None when the axis has no step or never settles); overshoot as a fraction of
the step; the steady-state error, mean |e| over the last 10 % of the samples (m). Then the base
vibration relative to static equilibrium (RMS and peak, m), the RMS of each actuator's effort
(N or N m), and divergence (NaN/Inf, |x_b - x_eq| above ``base_bound``, a joint beyond its URDF
limits): ``diverged`` and ``diverged_at`` (s). A diverged design never stops the batch.
"""

from __future__ import annotations

import ctypes
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

import numpy as np

from oscarm.errors import OscarmError
from oscarm.runtime.experiment import Experiment, Gains
from oscarm.runtime.library import LIBRARY, read_manifest

METRIC_AXIS = ("rms", "settling_time", "overshoot", "steady_state_error")


class ClosedLoopKernel:
    """A compiled closed-loop kernel (a folder from ``generate_closed_loop``), via ctypes."""

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        self.manifest = read_manifest(self.folder)
        info = self.manifest["closed_loop"]
        self.ns, self.m, self.nq = info["ns"], info["m"], info["nq"]
        self.obs = {k: slice(*v) for k, v in info["obs"].items()}
        self.nobs = max(s.stop for s in self.obs.values())
        self.cfg_names = tuple(info["cfg"])
        self.parameter_names = tuple(self.manifest["parameter_names"])
        self.joint_names = tuple(self.manifest["joint_names"])
        self.n_metrics = 4 * self.m + 4 + self.nq
        self._lib = ctypes.CDLL(str(self.folder / LIBRARY))
        self._drivers = {}
        for path, symbol in (("reference", "oscarm_simulate"), ("fast", "oscarm_simulate_fast"), ("scalar", "oscarm_simulate_scalar")):
            fn = getattr(self._lib, symbol)
            fn.restype = ctypes.c_int
            self._drivers[path] = fn
        spec = self.manifest["functions"]["step"]["inputs"]
        self.input_sizes = {i["name"]: i["shape"][0] for i in spec}

    @staticmethod
    def _run_with_progress(call, total: int) -> int:
        """Run the C call in a thread (ctypes releases the GIL) and show the samples it counts.

        The counter belongs to this call, so simulations running in parallel threads each show
        their own.
        """
        import threading

        from tqdm import tqdm

        counter = ctypes.c_longlong(0)
        box = {}
        thread = threading.Thread(target=lambda: box.setdefault("rc", call(ctypes.byref(counter))))
        thread.start()
        with tqdm(total=total, unit="sample", unit_scale=True, desc="simulating", leave=False) as bar:
            while thread.is_alive():
                thread.join(0.1)
                bar.n = min(total, counter.value)
                bar.refresh()
            bar.n = counter.value
            bar.refresh()
        return box["rc"]

    def run(self, s0: np.ndarray, inputs: dict[str, np.ndarray], n_samples: int, T: float,
            store: bool, nthreads: int | None = None, path: str = "fast", progress: bool = False):
        """Run the loop; returns (metrics, obs or None, states or None).

        ``s0`` has shape (n, ns); each input is (size,), (n, size) per design, or, for ``w``,
        (n_samples + 1, size) per sample. ``path`` picks the driver: ``"fast"`` (the emitted
        step, 8 designs per vector, the remainder one at a time; bit-identical to ``"scalar"``),
        ``"scalar"`` (the emitted step, one design at a time) or ``"reference"`` (CasADi's
        generated step).
        """
        if path not in self._drivers:
            raise OscarmError(f"unknown simulation path {path!r} (one of {', '.join(self._drivers)})")
        n = s0.shape[0]
        names = ("w", "gains", "p_plant", "p_ctrl", "ref", "cfg")
        ptrs = (ctypes.c_void_p * 6)()
        s_design = (ctypes.c_longlong * 6)()
        s_sample = (ctypes.c_longlong * 6)()
        keep = []
        for j, name in enumerate(names):
            a = np.ascontiguousarray(inputs[name], dtype=float)
            size = self.input_sizes[name]
            if a.shape[-1] != size:
                raise OscarmError(f"closed loop input {name} must have {size} columns, got {a.shape}")
            if a.ndim == 2 and name == "w":
                if a.shape[0] not in (1, n_samples + 1):
                    raise OscarmError("measurement noise must have one row per sample")
                s_sample[j] = size if a.shape[0] > 1 else 0
            elif a.ndim == 2:
                if a.shape[0] != n:
                    raise OscarmError(f"closed loop input {name} has {a.shape[0]} rows for {n} designs")
                s_design[j] = size
            keep.append(a)
            ptrs[j] = a.ctypes.data
        s0 = np.ascontiguousarray(s0, dtype=float)
        metrics = np.empty((n, self.n_metrics))
        obs = np.empty((n, n_samples + 1, self.nobs)) if store else None
        states = np.empty((n, n_samples + 1, self.ns)) if store else None
        window_start = n_samples - n_samples // 10 + 1
        call = lambda counter=None: self._drivers[path](
            ctypes.c_longlong(n), ctypes.c_longlong(n_samples), ctypes.c_double(T),
            s0.ctypes.data_as(ctypes.c_void_p), ctypes.c_longlong(self.ns), ptrs, s_design, s_sample,
            None if obs is None else obs.ctypes.data_as(ctypes.c_void_p),
            None if states is None else states.ctypes.data_as(ctypes.c_void_p),
            metrics.ctypes.data_as(ctypes.c_void_p), ctypes.c_longlong(window_start),
            ctypes.c_int(nthreads or os.cpu_count() or 1), counter,
        )
        rc = self._run_with_progress(call, n * (n_samples + 1)) if progress else call()
        if rc:
            raise OscarmError("the compiled closed loop failed")
        return metrics, obs, states


def finite_or_none(x) -> float | None:
    """``float(x)``, or None for None, NaN and infinities (JSON has no NaN)."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


@dataclass
class SimulationResult:
    """A batch of closed-loop runs (cf. python-control's time-response data).

    Trajectory arrays have a leading axis of designs and a time axis of N + 1 samples
    (t = 0, T, ..., N T); they are None when only metrics were kept.

    Attributes
    ----------
    experiment : Experiment
    gains : ndarray, shape (n, 3 m)
        The outer-loop gains per design ([Kp, Kd, Ki] per axis, or [ku, tu, N] for ZN).
    joint_names, task_axes : tuple of str
    t : ndarray, shape (N + 1,)
        Sample times, s.
    H, Hd, e : ndarray, shape (n, N + 1, m)
        True tip position, reference and error Hd - H, m.
    q, v : ndarray, shape (n, N + 1, nq)
        Joint positions (m, rad) and velocities (m/s, rad/s), model order.
    tau : ndarray, shape (n, N + 1, nq)
        Actuator efforts (N, N m): held over [t, t + T) in sampled mode.
    base : ndarray, shape (n, N + 1)
        Base displacement from static equilibrium, m.
    metrics : dict of str to ndarray
        ``rms``, ``settling_time``, ``overshoot``, ``steady_state_error`` (n, m); ``base_rms``,
        ``base_peak`` (n,); ``effort_rms`` (n, nq); ``diverged`` (n,) bool; ``diverged_at``
        (n,), s, NaN where not diverged.
    x_eq : ndarray, shape (n,)
        Static equilibrium of the base, m.
    H0 : ndarray, shape (n, m)
        Initial tip position, m.
    provenance : dict
        Kernel folder and hash, model, parameter values.
    """

    experiment: Experiment
    gains: np.ndarray
    joint_names: tuple[str, ...]
    task_axes: tuple[str, ...]
    t: np.ndarray
    metrics: dict[str, np.ndarray]
    x_eq: np.ndarray
    H0: np.ndarray
    H: np.ndarray | None = None
    Hd: np.ndarray | None = None
    e: np.ndarray | None = None
    q: np.ndarray | None = None
    v: np.ndarray | None = None
    tau: np.ndarray | None = None
    base: np.ndarray | None = None
    provenance: dict = field(default_factory=dict)

    @property
    def n(self) -> int:
        """Number of designs."""
        return self.gains.shape[0]

    def summary(self, i: int = 0) -> dict:
        """Metrics of design ``i`` as JSON-able data: SI units, None for undefined values."""
        out = {}
        for a, axis in enumerate(self.task_axes):
            out[axis] = {name: finite_or_none(self.metrics[name][i, a]) for name in METRIC_AXIS}
        out["base_rms"] = finite_or_none(self.metrics["base_rms"][i])
        out["base_peak"] = finite_or_none(self.metrics["base_peak"][i])
        out["effort_rms"] = {j: finite_or_none(x) for j, x in zip(self.joint_names, self.metrics["effort_rms"][i])}
        out["diverged"] = bool(self.metrics["diverged"][i])
        out["diverged_at"] = finite_or_none(self.metrics["diverged_at"][i])
        return out


def _metrics(raw: np.ndarray, m: int, nq: int, experiment: Experiment) -> dict[str, np.ndarray]:
    out = {name: raw[:, k * m:(k + 1) * m].copy() for k, name in enumerate(METRIC_AXIS)}
    out["base_rms"] = raw[:, 4 * m].copy()
    out["base_peak"] = raw[:, 4 * m + 1].copy()
    out["effort_rms"] = raw[:, 4 * m + 2:4 * m + 2 + nq].copy()
    out["diverged"] = raw[:, -2] == 1
    out["diverged_at"] = raw[:, -1].copy()
    no_step = np.abs(np.asarray(experiment.step)) == 0
    if experiment.reference == "circle":
        no_step[:] = True
    for name in ("settling_time", "overshoot"):
        out[name][:, no_step] = np.nan
    return out


def static_equilibrium(model, q: np.ndarray, p: np.ndarray | None, base: int) -> np.ndarray:
    """Base coordinate where the spring holds the weight: K q + g(q) = 0 along the base joint.

    Newton's method on the base coordinate alone, the arm joints fixed; ``q`` has shape (n, nq)
    and ``p`` (n, np) or None. Returns x_eq of shape (n,).
    """
    q = np.array(q, dtype=float)
    kw = {} if p is None else {"p": p}
    K = model.K(**({} if p is None else {"p": p[0]}))
    k = K[base, base]
    if k <= 0:
        raise OscarmError("the base joint has no spring (Kb = 0): it has no static equilibrium")
    for _ in range(3):
        residual = k * q[:, base] + model.g(q, **kw)[:, base]
        q[:, base] -= residual / k
    return q[:, base]


class Simulator:
    """A closed-loop experiment ready to run: model, kernel and initial state prepared once.

    ``Simulator(experiment).run(gains)`` is what :func:`simulate` does; keep the simulator to
    run many batches (a gain sweep) without re-reading the model or re-hashing the kernel.

    Parameters
    ----------
    experiment : Experiment, optional
        What to run (default: ``Experiment()``).
    params : str, Path or ParameterSet, optional
        The plant's parameter file (default: the built-in model).
    overrides : mapping, optional
        Parameter values replacing the file's.
    """

    def __init__(self, experiment: Experiment | None = None, params=None, overrides: Mapping[str, object] | None = None):
        from oscarm.runtime.library import load
        from oscarm.symbolic import generate
        from oscarm.symbolic.closed_loop import generate_closed_loop
        from oscarm.urdf import load_description

        self.experiment = experiment = experiment or Experiment()
        self.description = description = load_description(params, overrides)
        self.names = names = description.params.names
        self.m, self.nq = len(description.task_rows), description.nq
        if len(experiment.step) != self.m:
            raise OscarmError(f"step needs {self.m} values (one per task axis {', '.join(description.params.task_axes)})")
        for joint in experiment.initial_joints:
            if joint not in description.joint_names:
                raise OscarmError(f"initial_joints names {joint!r}, which is not a joint ({', '.join(description.joint_names)})")
        for name in experiment.model_error:
            if name not in names:
                raise OscarmError(f"model error names {name!r}, which is not a parameter ({', '.join(names)})")
        self.kernel = ClosedLoopKernel(generate_closed_loop(description, experiment).folder)
        self.model = load(generate(description, parametric=True))  # the description once, not re-expanded
        self.base = description.joint_names.index(description.params.base_joint)
        self.factors = np.array([experiment.model_error.get(name, 1.0) for name in names])
        self._prepared = {}

    def _prepare(self, p_plant: np.ndarray) -> dict:
        """Initial state, reference and configuration for each plant parameter set."""
        key = p_plant.tobytes()
        if key in self._prepared:
            return self._prepared[key]
        experiment, model, nq, m, base = self.experiment, self.model, self.nq, self.m, self.base
        p_ctrl = p_plant * self.factors
        q0 = np.zeros(nq)
        for joint, value in experiment.initial_joints.items():
            q0[self.description.joint_names.index(joint)] = value
        rows = p_plant.shape[0]
        q0 = np.repeat(q0[None, :], rows, axis=0)
        x_eq = static_equilibrium(model, q0, p_plant, base)
        q0[:, base] = x_eq + experiment.initial_base_offset
        v0 = np.zeros((rows, nq))
        v0[:, base] = experiment.initial_base_velocity
        H0 = np.atleast_2d(model.tip(q0, p=p_plant) if rows > 1 else model.tip(q0[0], p=p_plant[0]))
        H0_ctrl = np.atleast_2d(model.tip(q0, p=p_ctrl) if rows > 1 else model.tip(q0[0], p=p_ctrl[0]))
        parts = [q0, v0, np.zeros((rows, m)), H0_ctrl]
        if experiment.delay:
            parts += [q0, v0]
        s0 = np.hstack(parts)
        ref = np.hstack([H0, np.broadcast_to(np.asarray(experiment.step, float), (rows, m)),
                         np.full((rows, 1), experiment.move_time), np.full((rows, 1), experiment.circle_radius),
                         np.full((rows, 1), experiment.circle_period)])
        names = self.kernel.cfg_names
        cfg = np.tile(np.array([0.0 if k == "x_eq" else float(getattr(experiment, k)) for k in names]), (rows, 1))
        cfg[:, names.index("x_eq")] = x_eq
        N = experiment.n_samples
        if experiment.noise_std > 0:
            rng = np.random.default_rng(experiment.noise_seed)
            w = experiment.noise_std * rng.standard_normal((N + 1, 2 * nq))
        else:
            w = np.zeros((1, 2 * nq))
        one = rows == 1
        prepared = {
            "rows": rows, "s0": s0, "x_eq": x_eq, "H0": H0,
            "inputs": {"w": w, "p_plant": p_plant[0] if one else p_plant, "p_ctrl": p_ctrl[0] if one else p_ctrl,
                       "ref": ref[0] if one else ref, "cfg": cfg[0] if one else cfg},
        }
        self._prepared = {key: prepared}
        return prepared

    def gain_array(self, gains: Gains | None, allow_unstable: bool = False) -> np.ndarray:
        """The kernel's gain input, shape (n, 3 m), after the checks of Eq. 22."""
        experiment, m = self.experiment, self.m
        if experiment.controller == "zn":
            g = np.array([experiment.zn_ku] * m + [experiment.zn_tu] * m + [experiment.zn_N] * m)[None, :]
            return g if gains is None else np.repeat(g, gains.n, axis=0)
        gains = gains or Gains.of(40.0, 10.0, 0.0, m)
        gains.check(allow_unstable)
        return gains.as_array()

    def run(self, gains: Gains | None = None, *, p_plant: np.ndarray | None = None, store_trajectories: bool = True,
            allow_unstable: bool = False, nthreads: int | None = None, path: str = "fast",
            progress: bool = False, p_ctrl: np.ndarray | None = None) -> SimulationResult:
        """Run the experiment for a batch of designs (see :func:`simulate` for the parameters).

        ``path`` picks the compiled driver (``"fast"``, ``"scalar"`` or ``"reference"``, see
        :meth:`ClosedLoopKernel.run`); ``progress`` shows a progress bar of simulated samples
        on stderr while the compiled loop runs (in a thread; results are identical). ``p_ctrl``,
        shape (n, n_parameters), gives each design's controller model explicitly (ACCTC Monte
        Carlo), in place of the plant's parameters scaled by ``experiment.model_error``.
        """
        experiment, names, m, nq = self.experiment, self.names, self.m, self.nq
        gain_array = self.gain_array(gains, allow_unstable)
        n = gain_array.shape[0]
        if p_plant is None:
            p_plant = self.description.params.vector()[None, :]
        p_plant = np.atleast_2d(np.asarray(p_plant, dtype=float))
        if p_plant.shape[1] != len(names):
            raise OscarmError(f"p_plant needs {len(names)} columns ({', '.join(names)})")
        if p_plant.shape[0] not in (1, n):
            if n == 1:
                n = p_plant.shape[0]
                gain_array = np.repeat(gain_array, n, axis=0)
            else:
                raise OscarmError(f"p_plant has {p_plant.shape[0]} rows for {n} designs")
        prep = self._prepare(p_plant)
        s0 = prep["s0"] if prep["rows"] == n else np.repeat(prep["s0"], n, axis=0)
        inputs = dict(prep["inputs"], gains=gain_array)
        if p_ctrl is not None:
            if experiment.controller == "zn":
                raise OscarmError("p_ctrl per design is for the CCTC/ACCTC controller")
            p_ctrl = np.ascontiguousarray(np.atleast_2d(np.asarray(p_ctrl, dtype=float)))
            if p_ctrl.shape[1] != len(names) or p_ctrl.shape[0] not in (1, n):
                raise OscarmError(f"p_ctrl must have shape (1 or {n}, {len(names)})")
            inputs["p_ctrl"] = p_ctrl if p_ctrl.shape[0] > 1 else p_ctrl[0]
        N = experiment.n_samples
        raw, obs, states = self.kernel.run(s0, inputs, N, experiment.T, store_trajectories, nthreads, path, progress)
        result = SimulationResult(
            experiment=experiment,
            gains=gain_array,
            joint_names=self.description.joint_names,
            task_axes=tuple(self.description.params.task_axes),
            t=np.arange(N + 1) * experiment.T,
            metrics=_metrics(raw, m, nq, experiment),
            x_eq=np.broadcast_to(prep["x_eq"], (n,)).copy(),
            H0=np.broadcast_to(prep["H0"], (n, m)).copy(),
            provenance={"kernel": str(self.kernel.folder), "kernel_hash": self.kernel.manifest["hash"],
                        "model": self.description.params.name, "parameters": dict(zip(names, p_plant[0].tolist())),
                        "parameter_sets": p_plant.shape[0], "path": path},
        )
        if store_trajectories:
            L = self.kernel.obs
            result.H, result.Hd, result.e = obs[:, :, L["H"]], obs[:, :, L["Hd"]], obs[:, :, L["e"]]
            result.tau, result.base = obs[:, :, L["tau"]], obs[:, :, L["base"].start]
            result.q, result.v = states[:, :, :nq], states[:, :, nq:2 * nq]
        return result


def simulate(
    experiment: Experiment | None = None,
    gains: Gains | None = None,
    *,
    params=None,
    overrides: Mapping[str, object] | None = None,
    p_plant: np.ndarray | None = None,
    store_trajectories: bool = True,
    allow_unstable: bool = False,
    nthreads: int | None = None,
) -> SimulationResult:
    """Simulate a closed-loop experiment for a batch of gain designs.

    Parameters
    ----------
    experiment : Experiment, optional
        What to run (default: ``Experiment()``, exact CCTC, sampled at 1 ms, the Table 1 step).
    gains : Gains, optional
        Outer-loop gains per design (default: Kp = 40, Kd = 10, Ki = 0 on both axes). Ignored
        by the ZN controller, whose gains come from ``experiment.zn_*``.
    params : str, Path or ParameterSet, optional
        The plant's parameter file (default: the built-in model).
    overrides : mapping, optional
        Parameter values replacing the file's.
    p_plant : ndarray, optional
        One plant parameter vector per design, shape (n, n_parameters) in file order (the
        controller's model follows it, scaled by ``experiment.model_error``).
    store_trajectories : bool, default True
        Keep the trajectories; False keeps only the metrics (for large sweeps).
    allow_unstable : bool, default False
        Run designs that violate the Routh condition (Eq. 22) instead of refusing them.
    nthreads : int, optional
        Threads (default: all cores).

    Returns
    -------
    SimulationResult
    """
    return Simulator(experiment, params, overrides).run(
        gains, p_plant=p_plant, store_trajectories=store_trajectories, allow_unstable=allow_unstable,
        nthreads=nthreads,
    )
