"""The compiled closed loop from Python: CCTC (Eq. 19), ACCTC (Eq. 20) and the ZN PID (Eq. 31).

:func:`load_closed_loop` opens a kernel folder (written by :func:`oscarm.generate_closed_loop`)
and returns a :class:`ClosedLoop`; :meth:`ClosedLoop.run` runs an
:class:`~oscarm.experiment.Experiment` for a batch of gain designs (and, optionally, one plant
or controller parameter set per design) in generated C: controller, plant, RK4 and the loop
over samples are one compiled function, run over the designs on all cores. It returns a
:class:`SimulationResult` with the trajectories (or only the metrics) as read-only numpy arrays
in SI units.

Nothing here needs CasADi, Pinocchio, the model files or a C compiler: the folder carries its
library, the parametric ``K``, ``g`` and ``tip`` its start state needs, and in its manifest
every layout of the state, inputs, observations and metrics (:mod:`oscarm.manifest`). A folder
built on one machine runs on any machine whose CPU has the build's target features.

Metrics per task axis (Section 5): RMS error over the samples k = 1..N (Eq. 24, m); the 2 %
settling time (s; None when the axis has no step or never settles); overshoot as a fraction of
the step; the steady-state error, mean |e| over the last 10 % of the samples (m). Then the base
vibration relative to static equilibrium (RMS and peak, m), the RMS of each actuator's effort
(N or N m), and divergence (NaN/Inf, |x_b - x_eq| above ``base_bound``, a joint beyond its URDF
limits): ``diverged`` and ``diverged_at`` (s). A diverged design never stops the batch.
"""

from __future__ import annotations

import ctypes
import json
import os
import platform
import threading
import zipfile
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Mapping

import numpy as np

from oscarm.checks import boolean, in_kind_range, nearest, thread_count
from oscarm.coordinates import ROTATION_AXES, split_task_axes
from oscarm.errors import FileProblem, InternalError, InvalidType, InvalidValue, OscarmError, file_problem, warn
from oscarm.experiment import (
    MAX_SUBSTEPS,
    STREAMED_DISTURBANCES,
    Experiment,
    Gains,
    check_experiment,
    experiment_from_mapping,
)
from oscarm.manifest import (
    DIVERGED_JOINT,
    DIVERGED_NAN,
    DIVERGED_NONE,
    LIBRARY,
    METRIC_AXIS,
    REBUILD_HINT,
    Layout,
    read_manifest,
)
from oscarm.records import FrozenDict, finite_or_none, freeze, freeze_array, same
from oscarm.runtime.excitation import SPARE_ROWS, BaseGeometry, Excitation, excitation_stream
from oscarm.runtime.library import CompiledModel, open_library
from oscarm.stability import LoopStability, check_stability, loop_stability, rk4_limiting_mode, rk4_stable_dt

#: The most bytes of stored trajectories a run may ask for, whatever the machine: 4 GiB.
TRAJECTORY_CAP = 4 * 1024**3


def trajectory_bound() -> int:
    """The bound on one run's stored trajectories, bytes: min(4 GiB, a quarter of the RAM).

    The RAM is ``os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")``; where the system
    does not say (not POSIX), the bound is :data:`TRAJECTORY_CAP`.

    Returns
    -------
    int
        Bytes.
    """
    try:
        ram = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):
        return TRAJECTORY_CAP
    return min(TRAJECTORY_CAP, ram // 4) if ram > 0 else TRAJECTORY_CAP


#: Stored trajectories larger than this (bytes, :func:`trajectory_bound`) are refused unless
#: ``allow_large=True``: a sweep that asks for them by mistake should fail at once, not
#: exhaust the machine's memory.
MAX_TRAJECTORY_BYTES = trajectory_bound()
#: After a run with diverged designs, the RK4 bound (:meth:`ClosedLoop.rk4_dt_bound`) is read for
#: at most this many distinct plants among them (one joint-space inertia each).
RK4_HINT_PLANTS = 8
#: Most Newton steps of the static equilibrium (one is exact for a prismatic base along gravity).
EQUILIBRIUM_ITERATIONS = 50
#: The automatic start pose: each joint's range shrunk by this fraction at either end (a range
#: of [-pi, pi] where a revolute joint has no limits, [-0.5, 0.5] m for a prismatic one) ...
POSE_MARGIN = 0.1
#: ... its midpoint, unless sigma_min(J) < POSE_REGULARITY sigma_max(J) there; then the best of
#: POSE_SAMPLES uniform draws of numpy.random.default_rng(POSE_SEED) in the shrunk box.
POSE_REGULARITY = 0.05
POSE_SAMPLES = 256
POSE_SEED = 0
#: A start pose whose smallest singular value of J is below this is refused as singular.
POSE_SINGULAR = 1e-3


@dataclass(frozen=True)
class StartPose:
    """Where a run starts: the arm joints' values, where they came from, how regular J is.

    Attributes
    ----------
    q0 : mapping of str to float
        Every coordinate but the base's (which starts at static equilibrium), rad or m.
    source : {"experiment", "params", "auto"}
        The source of highest precedence that named a joint: the experiment's
        ``initial_joints``, the parameter file's ``[initial]``, or none (automatic).
    sigma_min, sigma_max : float
        Extreme singular values of the task Jacobian J at the pose (base at 0).
    """

    q0: Mapping[str, float]
    source: str
    sigma_min: float
    sigma_max: float

    def __post_init__(self):
        object.__setattr__(self, "q0", FrozenDict(self.q0))


def _check_finite(p: np.ndarray, what: str, names) -> None:
    """Refuse a parameter array with a NaN or an infinity, naming the first (row and parameter)."""
    bad = np.argwhere(~np.isfinite(p))
    if bad.size:
        row, column = (int(x) for x in bad[0])
        at = f"[{row}, {names[column]}]" if p.shape[0] > 1 else f"[{names[column]}]"
        raise InvalidValue(f"{what}{at} is {float(p[row, column])}: parameters must be finite")


#: What :meth:`SimulationResult.save` writes, for :meth:`SimulationResult.load` to check.
RESULT_FORMAT = "oscarm simulation result 1"
#: The result's array attributes, as stored by :meth:`SimulationResult.save`.
RESULT_ARRAYS = ("gains", "t", "x_eq", "H0", "H", "Hd", "e", "q", "v", "tau", "base")


def _json_default(value):
    """JSON for what a provenance may hold besides JSON's own types (numpy scalars and arrays)."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON-able")


def _rebuild_result(values: dict) -> "SimulationResult":
    """A :class:`SimulationResult` from its fields (unpickling)."""
    return SimulationResult(**values)


def check_substeps(experiment: Experiment, allow_large: bool | None = False) -> None:
    """Refuse, in one line, more than :data:`~oscarm.experiment.MAX_SUBSTEPS` RK4 sub-steps per sample.

    Each sub-step costs about what a sample costs (the controller's work aside), so T / dt
    beyond the bound is more often a unit slip (dt in ms) than a plan.

    Parameters
    ----------
    experiment : Experiment
        Its ``substeps`` (T / dt) is checked.
    allow_large : bool or None, default False
        Accept any count. None: the caller cannot (sweeps and tuning), and the refusal says what
        else to change.

    Raises
    ------
    InvalidValue
        If ``experiment.substeps`` (T / dt) exceeds the bound and ``allow_large`` is not True.
    """
    if experiment.substeps > MAX_SUBSTEPS and not allow_large:
        remedy = ("pass allow_large=True (oscarm simulate --allow-large) to run it" if allow_large is False else
                  "sweeps and tuning take no more: a shorter T, or less damping on the joint that needs so small a dt "
                  "(a [dampers] entry replaces a URDF's)")
        raise InvalidValue(
            f"T / dt = {experiment.T:g} s / {experiment.dt:g} s = {experiment.substeps} RK4 sub-steps per sample "
            f"exceeds {MAX_SUBSTEPS} (each costs about a sample's work); {remedy}")


def _parameter_rows(p, what: str) -> np.ndarray:
    """Parameter sets as a float array of at least two dimensions (rows), or a one-line error."""
    try:
        a = p if isinstance(p, np.ndarray) else np.asarray(p)
        if a.dtype.kind not in "fiu":  # numpy would read "1" as 1.0
            raise TypeError
        return np.atleast_2d(np.asarray(a, dtype=float))
    except (TypeError, ValueError):
        raise InvalidType(f"{what} must be real numbers, one row of parameters per design (got {p!r})") from None


class LoopArgs(ctypes.Structure):
    """The C drivers' argument struct, ``oscarm_loop_args`` (symbolic/templates/loop.c)."""

    _fields_ = [
        ("n_designs", ctypes.c_longlong),
        ("n_samples", ctypes.c_longlong),
        ("T", ctypes.c_double),
        ("substeps", ctypes.c_longlong),
        ("dt", ctypes.c_double),
        ("s0", ctypes.c_void_p),
        ("s0_stride", ctypes.c_longlong),
        ("inputs", ctypes.c_void_p),
        ("stride_design", ctypes.c_void_p),
        ("stride_sample", ctypes.c_void_p),
        ("obs_out", ctypes.c_void_p),
        ("state_out", ctypes.c_void_p),
        ("metrics", ctypes.c_void_p),
        ("window_start", ctypes.c_longlong),
        ("progress", ctypes.c_void_p),
        ("nthreads", ctypes.c_int),
    ]


@dataclass(frozen=True, eq=False)
class SimulationResult:
    """A batch of closed-loop runs (cf. python-control's time-response data). Immutable.

    Trajectory arrays have a leading axis of designs and a time axis of N + 1 samples
    (t = 0, T, ..., N T); they are None when only metrics were kept. Every array is read-only,
    also after a round trip through :mod:`pickle` (how a result is saved whole; ``oscarm
    simulate --out`` writes CSV and JSON). Two results are ``==`` when they hold the same data
    (experiment, gains, metrics and trajectories, array for array, NaN equal to NaN), whatever
    their provenance: a rerun, on the scalar or the fast path, here or on another machine of the
    same build key, is equal.

    Attributes
    ----------
    experiment : Experiment
    gains : ndarray, shape (n, 3 m)
        The outer-loop gains per design ([Kp, Kd, Ki] per axis, or [ku, tu, N] for ZN).
    joint_names, task_axes : tuple of str
    t : ndarray, shape (N + 1,)
        Sample times, s.
    metrics : mapping of str to ndarray
        ``rms``, ``settling_time``, ``overshoot``, ``steady_state_error`` (n, m); ``base_rms``,
        ``base_peak`` (n,), or (n, nb) for a base of nb > 1 joints; ``effort_rms`` (n, nq);
        ``diverged`` (n,) bool; ``diverged_at`` (n,), s, NaN where not diverged;
        ``diverged_reason`` (n,) str: ``""`` where not diverged, else ``"nan"`` (a non-finite
        state), ``"base_bound:<base joint>"`` or ``"joint_limit:<joint>"``.
    x_eq : ndarray, shape (n,), or (n, nb) for a base of several joints
        Static equilibrium of the base, m (rad on a revolute base joint).
    H0 : ndarray, shape (n, m)
        Initial task coordinates: the tip's position, m (0 rad on a rotational axis, which is
        measured from the start orientation).
    H, Hd, e : ndarray, shape (n, N + 1, m)
        True task coordinates, reference and error, m on a position axis (e = Hd - H) and rad
        on a rotational one (H the component of log(R R0^T), e that of log(R_d R^T)).
    q, v : ndarray, shape (n, N + 1, nq)
        Joint positions (m, rad) and velocities (m/s, rad/s), model order.
    tau : ndarray, shape (n, N + 1, nq)
        Actuator efforts (N, N m): held over [t, t + T) in sampled mode.
    base : ndarray, shape (n, N + 1), or (n, N + 1, nb) for a base of several joints
        Base displacement from static equilibrium, m (rad on a revolute base joint).
    provenance : mapping
        Kernel folder and hash, model, parameter values, code path.
    """

    experiment: Experiment
    gains: np.ndarray
    joint_names: tuple[str, ...]
    task_axes: tuple[str, ...]
    t: np.ndarray
    metrics: Mapping[str, np.ndarray]
    x_eq: np.ndarray
    H0: np.ndarray
    H: np.ndarray | None = None
    Hd: np.ndarray | None = None
    e: np.ndarray | None = None
    q: np.ndarray | None = None
    v: np.ndarray | None = None
    tau: np.ndarray | None = None
    base: np.ndarray | None = None
    provenance: Mapping = FrozenDict()

    def __post_init__(self):
        for name in RESULT_ARRAYS:
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, freeze_array(value))
        object.__setattr__(self, "metrics", freeze(dict(self.metrics)))
        object.__setattr__(self, "provenance", freeze(dict(self.provenance)))

    def __reduce__(self):
        # Through the constructor, so that an unpickled result's arrays are read-only again.
        return _rebuild_result, ({f.name: getattr(self, f.name) for f in fields(self)},)

    def __eq__(self, other) -> bool:
        # The data, not the provenance (which names the folder, the path taken and the versions
        # the same numbers came from).
        if not isinstance(other, SimulationResult):
            return NotImplemented
        return all(same(getattr(self, f.name), getattr(other, f.name)) for f in fields(self) if f.name != "provenance")

    __hash__ = None  # equal by value, and holds arrays

    @property
    def n(self) -> int:
        """Number of designs."""
        return self.gains.shape[0]

    def save(self, path: str | Path) -> Path:
        """Write the result whole to one ``.npz`` file (numpy's format, no pickle), all or nothing.

        Every array is stored as it is, bit for bit; the experiment, names and provenance as
        JSON beside them. :meth:`load` reads it back ``==`` to this result, in any Python with
        numpy (``numpy.load(path)`` alone gives the arrays, under their attribute names and
        ``metrics/<name>``).

        Parameters
        ----------
        path : str or Path
            The file; ``.npz`` is appended when missing. An existing file is replaced only once
            the new one is complete.

        Returns
        -------
        Path
            The file written.
        """
        path = Path(path)
        path = path if path.suffix == ".npz" else path.with_name(path.name + ".npz")
        arrays = {name: getattr(self, name) for name in RESULT_ARRAYS if getattr(self, name) is not None}
        arrays.update({f"metrics/{name}": value for name, value in self.metrics.items()})
        meta = {"format": RESULT_FORMAT, "experiment": {f.name: getattr(self.experiment, f.name)
                                                        for f in fields(self.experiment)},
                "joint_names": list(self.joint_names), "task_axes": list(self.task_axes),
                "provenance": self.provenance}
        arrays["meta"] = np.array(json.dumps(meta, default=_json_default))
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            # A name of its own, opened exclusively: the file gets the umask's mode, as the CSV
            # beside it (mkstemp's would be the owner's alone).
            partial = path.parent / f".{path.name}.partial-{os.getpid()}-{os.urandom(4).hex()}"
            try:
                with open(partial, "xb") as out:
                    np.savez(out, **arrays)
                os.replace(partial, path)
            except BaseException:
                partial.unlink(missing_ok=True)
                raise
        except OSError as exc:
            raise file_problem(exc, "saving a simulation result") from None
        return path

    @classmethod
    def load(cls, path: str | Path) -> "SimulationResult":
        """A result written by :meth:`save`: equal to the one saved, read-only like it.

        Parameters
        ----------
        path : str or Path
            The file, as :meth:`save` was given it (``.npz`` appended when missing), or a folder
            ``oscarm simulate --out`` wrote (its ``result.npz``).

        Raises
        ------
        MissingFile, FileProblem
            If ``path`` cannot be read, or is not a result :meth:`save` wrote (one line naming
            what is wrong with it).
        """
        path = Path(path)
        if path.suffix == ".json":
            raise FileProblem(f"{path}: a JSON file, not a saved result: load the result.npz beside it")
        if path.is_dir():
            path = path / "result.npz"
        elif not path.exists() and path.suffix != ".npz":
            path = path.with_name(path.name + ".npz")
        try:
            data = np.load(path, allow_pickle=False)
            if not isinstance(data, np.lib.npyio.NpzFile):  # a .npy: one array
                raise ValueError(f"a {type(data).__name__}, not an archive of arrays")
            with data:
                stored = {name: data[name] for name in data.files}
        except OSError as exc:
            raise file_problem(exc, "loading a simulation result") from None
        except (ValueError, EOFError, zipfile.BadZipFile) as exc:  # not an .npz, or cut short
            raise FileProblem(f"{path}: not a simulation result .npz, or a damaged one ({exc})") from None
        try:
            meta = json.loads(str(stored.pop("meta")))
            if meta.get("format") != RESULT_FORMAT:
                raise ValueError(f"format {meta.get('format')!r}, not {RESULT_FORMAT!r}")
            metrics = {name.partition("/")[2]: stored.pop(name) for name in list(stored) if name.startswith("metrics/")}
            return cls(experiment=experiment_from_mapping(meta["experiment"], f"{path}'s experiment"),
                       joint_names=tuple(meta["joint_names"]), task_axes=tuple(meta["task_axes"]),
                       metrics=metrics, provenance=meta["provenance"], **stored)
        except (KeyError, TypeError, ValueError, OscarmError) as exc:
            raise FileProblem(f"{path}: not a simulation result oscarm can read ({exc})") from None

    def summary(self, i: int = 0) -> dict:
        """Metrics of design ``i`` as JSON-able data: SI units, None for undefined values."""
        out = {}
        for a, axis in enumerate(self.task_axes):
            out[axis] = {name: finite_or_none(self.metrics[name][i, a]) for name in METRIC_AXIS}
        for name in ("base_rms", "base_peak"):  # a number for a base of one joint, {joint: value} for several
            value = self.metrics[name][i]
            out[name] = finite_or_none(value) if np.ndim(value) == 0 else {
                joint: finite_or_none(x) for joint, x in zip(self.provenance.get("base_joints", ()), value)}
        out["effort_rms"] = {j: finite_or_none(x) for j, x in zip(self.joint_names, self.metrics["effort_rms"][i])}
        out["diverged"] = bool(self.metrics["diverged"][i])
        out["diverged_at"] = finite_or_none(self.metrics["diverged_at"][i])
        out["diverged_reason"] = str(self.metrics["diverged_reason"][i]) or None
        return out


def _reference_call(model: CompiledModel, name: str, *inputs: np.ndarray) -> np.ndarray:
    """``model.name`` for a batch of states with CasADi's code, one state at a time.

    Bit-identical to single calls, and thread-safe (no shared workspace); the first output.
    The last input is the parameter set, dropped for a baked model.
    """
    sig = model.signatures[name]
    arrays = [np.ascontiguousarray(np.atleast_2d(x), dtype=float) for x in (inputs if model.parametric else inputs[:-1])]
    n = arrays[0].shape[0] if arrays else 1
    rows, cols = sig.outputs[0][1]
    out = np.empty((n, rows * cols))
    model.batch(name, *arrays, out=[out], path="reference")
    return out.reshape((n, rows, cols) if cols > 1 else (n, rows))


def task_start(model: CompiledModel, task_axes, q0: np.ndarray, p: np.ndarray, R0: np.ndarray | None = None):
    """The task coordinates at the start poses ``q0`` (shape (rows, nq)) and the tip's start
    orientation: (H0, shape (rows, m); R0, shape (rows, 9), row by row, or (rows, 0) without
    rotational axes).

    A position axis' H0 is the tip's position; a rotational axis' is the component of
    log(R R0^T), 0 at ``p`` itself (pass the plant's ``R0`` to have the controller's model
    measure its own start orientation from it).
    """
    position, rotation = split_task_axes(task_axes)

    def call(name):
        return _reference_call(model, name, q0, p)

    H0 = np.zeros((q0.shape[0], len(task_axes)))
    if position:
        H0[:, list(position)] = call("tip")
    if not rotation:
        return H0, np.zeros((q0.shape[0], 0))
    R = call("tip_placement")[:, :3, :3]
    if R0 is None:
        return H0, R.reshape(len(R), 9)
    from scipy.spatial.transform import Rotation

    components = [ROTATION_AXES.index(task_axes[i]) for i in rotation]
    relative = R @ R0.reshape(-1, 3, 3).transpose(0, 2, 1)
    H0[:, list(rotation)] = Rotation.from_matrix(relative).as_rotvec()[:, components]
    return H0, R0


def static_equilibrium(model: CompiledModel, q: np.ndarray, p: np.ndarray, bases, load: np.ndarray | None = None,
                       ) -> np.ndarray:
    """Base coordinates where the springs hold the weight: K q + g(q) = load along the base joints.

    Newton's method on the base coordinates alone, the arm joints fixed, with the stiffness of
    the potential K_bb + dg_b/dq_b (the weight's part by forward differences); refused in one
    line where it finds no stable equilibrium (not converged, or that stiffness not positive
    definite there). Each parameter row has its own K.

    Parameters
    ----------
    model : CompiledModel
        The parametric dynamics (``K`` and ``g``).
    q : ndarray, shape (n, nq)
        Configurations (the base coordinate is the starting guess).
    p : ndarray, shape (n, n_parameters)
        Parameter set per configuration.
    bases : int or sequence of int
        The base coordinates.
    load : ndarray, shape (nb,) or (n, nb), optional
        A generalised force on the base joints besides the weight (N, N m): a streamed
        excitation's at t = 0, its forces plus its springs' pull toward their displaced
        anchors K x_a (:meth:`ClosedLoop._prepare`). Default none.

    Returns
    -------
    ndarray, shape (n,) for one base coordinate, (n, nb) for several
        x_eq, m (or rad).
    """
    one = isinstance(bases, (int, np.integer))
    bases = [int(bases)] if one else [int(b) for b in bases]
    q = np.array(q, dtype=float)
    K = _reference_call(model, "K", p)  # one stiffness matrix per parameter row (a baked model: one)
    K_bb = K[:, bases][:, :, bases]
    springless = np.flatnonzero(np.any(np.diagonal(K_bb, axis1=1, axis2=2) <= 0, axis=0))
    if springless.size:
        joint = model.joint_names[bases[springless[0]]]
        raise InvalidValue(f"base joint {joint} has no spring (its stiffness is 0): it has no static equilibrium; "
                           "its [springs] parameter needs a value > 0")

    def gravity(q):
        return model.g(q, p=p) if model.parametric else model.g(q)

    extra = np.zeros(len(bases)) if load is None else np.asarray(load, dtype=float)

    def residual_of(q):
        g = gravity(q)
        return np.einsum("nij,nj->ni", K, q)[:, bases] + g[:, bases] - extra, g

    def stiffness_at(q, g):
        """The potential's stiffness K_bb + dg_b/dq_b, the weight's part by forward differences
        (it is 0 for a prismatic base along gravity)."""
        G = np.empty((q.shape[0], len(bases), len(bases)))
        for k, b in enumerate(bases):
            h = 1e-7 * max(1.0, float(np.abs(q[:, b]).max()))
            shifted = q.copy()
            shifted[:, b] += h
            G[:, :, k] = (gravity(shifted)[:, bases] - g[:, bases]) / h
        return K_bb + G

    for _ in range(EQUILIBRIUM_ITERATIONS):
        residual, g = residual_of(q)
        if np.all(np.abs(residual) <= 1e-13 * np.maximum(1.0, np.abs(g[:, bases]))):
            break
        q[:, bases] -= np.linalg.solve(stiffness_at(q, g), residual[..., None])[..., 0]  # Newton
    residual, g = residual_of(q)
    residual = np.abs(residual)
    # A stable equilibrium: converged, and the potential's stiffness there positive definite.
    stiffness = stiffness_at(q, g) if np.isfinite(q[:, bases]).all() else np.full_like(K_bb, np.nan)
    stable = bool(np.all(np.linalg.eigvalsh(0.5 * (stiffness + np.swapaxes(stiffness, 1, 2))) > 0)) \
        if np.isfinite(stiffness).all() else False
    if not np.all(residual <= 1e-9 * np.maximum(1.0, np.abs(g[:, bases]))) or not np.isfinite(q[:, bases]).all() \
            or not stable:
        spring = ", ".join(f"{x:g}" for x in np.diagonal(K_bb[0]))
        raise InvalidValue(f"the base's spring(s) (stiffness {spring}) cannot hold the arm's weight: no stable static "
                          f"equilibrium of the base found (residual {np.nanmax(residual):.3g}); stiffen the spring or "
                          "lighten the arm")
    return q[:, bases[0]] if one else q[:, bases]


#: Runs of more design-samples than this run the C call in a thread, so that an interrupt
#: (Ctrl-C, a notebook's stop) stops it within 1024 samples of a design instead of after the
#: whole batch (about 50 ms of the 2R's batch, 3 s of one Panda trajectory; a shorter run is over
#: soon enough, and a thread and an OpenMP team per run cost it up to a couple of milliseconds).
INTERRUPTIBLE_SAMPLES = 1_000_000
#: What the counter is set to when a run is interrupted: the drivers stop when it is negative.
_STOP = -(1 << 62)


def _oscarm_version() -> str:
    """The installed oscarm's version (its distribution's metadata)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("oscarm")
    except PackageNotFoundError:  # run from a source tree that is not installed
        return "unknown"


def _run_interruptible(call, total: int, show: bool) -> int:
    """Run the C call in a thread (ctypes releases the GIL), showing the samples it counts if
    ``show``, and stop it on an interrupt: the counter made negative, the call waited for (its
    buffers stay alive until it has returned, whatever else arrives meanwhile), then
    ``KeyboardInterrupt`` saying how far it got.

    The counter belongs to this call, so simulations running in parallel threads each show and
    stop their own.
    """
    from contextlib import nullcontext

    counter = ctypes.c_longlong(0)
    box = {}
    # Completion is an Event of our own, not Thread.join: a join that an interrupt breaks into
    # can leave the thread marked as ended while it runs (CPython before 3.13).
    finished = threading.Event()

    def run():
        try:
            box["rc"] = call(ctypes.addressof(counter))
        finally:
            finished.set()

    thread = threading.Thread(target=run, daemon=True)
    if show:
        from tqdm import tqdm

        bar = tqdm(total=total, unit="sample", unit_scale=True, desc="simulating", leave=False)
    else:
        bar = nullcontext()
    with bar:
        try:
            thread.start()
            while not finished.wait(0.1):
                if show:
                    bar.n = min(total, counter.value)
                    bar.refresh()
        except BaseException as exc:  # whatever stops the wait stops the call first
            done = _stop_and_wait(counter, finished, started=thread.ident is not None)
            if isinstance(exc, KeyboardInterrupt):
                raise KeyboardInterrupt(f"simulation interrupted after {done} of {total} design-samples") from None
            raise
        if show:
            bar.n = counter.value
            bar.refresh()
    return box["rc"]


def _stop_and_wait(counter: ctypes.c_longlong, finished: threading.Event, started: bool) -> int:
    """Ask the running call to stop and wait until it has returned, through any further
    interrupt (a second Ctrl-C is answered by this stop, which takes at most 1024 samples of a
    design); returns the design-samples it had simulated."""
    done = counter.value
    counter.value = _STOP
    while started and not finished.is_set():
        try:
            finished.wait()
        except BaseException:  # noqa: S112 - the call must return before its buffers go
            continue
    return done + max(0, counter.value - _STOP)


class ClosedLoop:
    """A compiled closed-loop kernel, loaded: runs any experiment of its structure.

    Use :func:`load_closed_loop`. The kernel was generated for one
    :meth:`Experiment.structural_key` (controller, mode, reference kind, ...); every other
    field of an experiment (horizon, T, dt, the step, offsets, noise, limits, ...) is a run-time
    input, as are the gains and the plant's and controller's parameters.

    Attributes
    ----------
    folder : Path
    manifest : dict
    hash : str
    structure : mapping
        The structural key the kernel was generated for.
    joint_names, joint_types, task_axes, parameter_names : tuple of str
    parameter_kinds : mapping of str to str
        ``mass``, ``length``, ``stiffness``, ... per parameter.
    default_parameters : ndarray, shape (n_parameters,)
        The default ``p_plant``: the values of whoever generated the folder first (one kernel
        serves every parameter set of a model), so pass your own; a
        :class:`oscarm.simulation.Simulator` passes its parameter file's.
    layouts : mapping of str to Layout
        State, input, observation and metrics layouts, from the manifest.
    model : CompiledModel
        The kernel's own parametric ``K``, ``g`` and ``tip``.
    """

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        manifest = read_manifest(self.folder, verify_files=[LIBRARY])
        if manifest.get("kind") != "closed-loop" or "closed_loop" not in manifest:
            raise InvalidValue(f"{self.folder} is not a closed-loop kernel (it holds {manifest.get('kind', 'something else')})")
        try:
            self._read(manifest)
        except (KeyError, ValueError, TypeError) as exc:
            raise FileProblem(f"{self.folder} is corrupt: its manifest does not describe a kernel ({exc!r}); "
                              f"{REBUILD_HINT}") from None
        lib = open_library(self.folder, manifest)
        self.model = CompiledModel(self.folder, _manifest=manifest, _lib=lib)
        size = lib.oscarm_loop_args_size
        size.restype, size.argtypes = ctypes.c_longlong, ()
        if size() != ctypes.sizeof(LoopArgs):
            raise FileProblem(f"{self.folder}: its drivers take a {size()}-byte argument struct, this oscarm a "
                              f"{ctypes.sizeof(LoopArgs)}-byte one (built by another version); {REBUILD_HINT}")
        self._drivers = {}
        for path, symbol in manifest["closed_loop"]["drivers"].items():
            fn = getattr(lib, symbol)
            fn.restype, fn.argtypes = ctypes.c_int, (ctypes.POINTER(LoopArgs),)
            self._drivers[path] = fn
        self._lib = lib
        self._prepared: tuple = ()

    def _read(self, manifest: dict) -> None:
        """The kernel's description from its manifest (KeyError/ValueError if it lacks one)."""
        self.manifest = manifest
        info = manifest["closed_loop"]
        self.hash: str = manifest["hash"]
        self.structure = FrozenDict(info["structure"])
        self.joint_names: tuple[str, ...] = tuple(manifest["joint_names"])
        self.joint_types: tuple[str, ...] = tuple(manifest["joint_types"])
        self.task_axes: tuple[str, ...] = tuple(manifest["task_axes"])
        self.parameter_names: tuple[str, ...] = tuple(manifest["parameter_names"])
        self.parameter_kinds = FrozenDict(manifest["parameter_kinds"])
        self.default_parameters = freeze_array(
            [manifest["inputs"]["parameters"][n]["value"] for n in self.parameter_names], dtype=float)
        #: Whether the parameters are run-time inputs (else compiled in: ``p_plant``, ``p_ctrl``
        #: are refused and the model error is the kernel's).
        self.parametric: bool = bool(manifest["parametric"])
        inputs = manifest.get("inputs", {})
        #: What made the results: this oscarm, numpy and Python running it, and the CasADi and
        #: Pinocchio that derived the kernel (its manifest's), written into every result's provenance.
        self.versions: dict = {"oscarm": _oscarm_version(), "numpy": np.__version__, "python": platform.python_version(),
                               "casadi": inputs.get("casadi_version"), "pinocchio": inputs.get("pinocchio_version")}
        #: How the kernel's library was built: compiler, its version, flags, target (the build key).
        self.build_record: dict = {k: manifest["build"].get(k) for k in ("compiler_version", "flags", "target_isa")}
        #: Why a baked kernel is baked (the model's fields not affine in its parameters, or it
        #: was asked so), as its build recorded it; None for a parametric one.
        self.baked_because: str | None = None if self.parametric else str(
            manifest.get("baked_because") or "its parameters are compiled in")
        self.baked_parameters = FrozenDict((n, p["value"]) for n, p in manifest["inputs"]["parameters"].items())
        self.layouts = FrozenDict((k, Layout.from_json(v)) for k, v in info["layouts"].items())
        self.nq, self.m = len(self.joint_names), len(self.task_axes)
        #: The base joints and their coordinates (the parameter file's order); ``base`` is the first's.
        self.base_joints: tuple[str, ...] = tuple(info["base_joints"])
        self.bases: tuple[int, ...] = tuple(self.joint_names.index(n) for n in self.base_joints)
        self.base = self.bases[0]
        #: The base joint impulse and sine excitations act on.
        self.base_excited: str = info["base_excited"]
        #: The base joints' world axes at the neutral pose and gravity's direction and parameter
        #: (what a sea needs, :class:`oscarm.runtime.excitation.BaseGeometry`).
        self.base_axes = freeze_array(info["base_axes"], dtype=float)
        self.gravity_direction = freeze_array(info["gravity_direction"], dtype=float)
        self.gravity_parameter: str = info["gravity_parameter"]
        #: The parameter file's response amplitude operators per base joint (none: 1).
        self.rao = freeze(info["rao"])
        #: The coordinates without an actuator (their effort is 0): the passive base's, or none.
        self.passive_joints: tuple[str, ...] = tuple(info["passive_joints"])
        self._inputs = tuple(info["inputs"])
        self.lower = np.array([np.nan if x is None else float(x) for x in info["limits"]["lower"]])
        self.upper = np.array([np.nan if x is None else float(x) for x in info["limits"]["upper"]])
        self.initial = FrozenDict(info["initial"])
        self.effort = freeze_array([np.inf if x is None else float(x) for x in info["effort"]], dtype=float)
        missing = [name for name in (*self._inputs, "state", "obs", "metrics") if name not in self.layouts]
        if missing:
            raise KeyError(f"layouts {missing}")

    def __repr__(self) -> str:
        key = ", ".join(f"{k}={v}" for k, v in self.structure.items())
        return f"ClosedLoop({self.manifest['model']!r}, {key}, folder={str(self.folder)!r})"

    def check(self, experiment: Experiment) -> None:
        """Refuse, in one line, an experiment this kernel cannot run.

        Raises
        ------
        OscarmError
            If the experiment's structural key differs from the kernel's (naming the fields),
            its step has the wrong length, or it names joints or parameters the model lacks.
        """
        experiment = self.resolve(experiment)
        key = experiment.structural_key()
        if key != dict(self.structure):
            diff = ", ".join(f"{k} = {key.get(k)!r} (kernel: {self.structure.get(k)!r})"
                             for k in dict.fromkeys([*key, *self.structure]) if key.get(k) != self.structure.get(k))
            raise InvalidValue(f"this kernel was generated for another experiment structure: {diff}; "
                              "generate one for it (oscarm generate --closed-loop, or oscarm.simulation.Simulator)")
        for joint in experiment.initial_joints:
            if joint not in self.joint_names:
                raise InvalidValue(f"initial_joints names {joint!r}, which is not a joint"
                                   f"{nearest(joint, self.joint_names)} ({', '.join(self.joint_names)})")
        experiment.check_base(self.base_joints)
        if not self.parametric:
            baked = {k: v for k, v in (self.manifest["closed_loop"]["model_error"] or {}).items() if v != 1.0}
            given = {k: v for k, v in experiment.model_error.items() if v != 1.0}
            if given != baked:
                raise InvalidValue(f"this baked kernel compiles in the model error {baked or 'none'}; the experiment asks "
                                  f"for {given or 'none'}: generate a kernel for it")
            return
        for name in experiment.model_error:
            if name not in self.parameter_names:
                raise InvalidValue(f"model error names {name!r}, which is not a parameter ({', '.join(self.parameter_names)})")

    def start_pose(self, experiment: Experiment | None = None, p: np.ndarray | None = None) -> StartPose:
        """The start pose of an experiment: named joints, then an automatic regular pose.

        Each arm joint takes, in order of precedence, the experiment's ``initial_joints``
        (``--q0`` or a config file), the parameter file's ``[initial]`` table, or the automatic
        value: the midpoint of its limits (0 without limits), or, if J is near-singular there
        (sigma_min < 0.05 sigma_max), the most regular of 256 seeded draws in the limits shrunk
        by 10 % at either end (:data:`POSE_MARGIN` and the constants beside it). Named joints keep
        their values during the search.

        Parameters
        ----------
        experiment : Experiment, optional
            Default ``Experiment()``.
        p : ndarray, shape (n_parameters,), optional
            The plant's parameters J is evaluated with (default: :attr:`default_parameters`).

        Returns
        -------
        StartPose

        Raises
        ------
        OscarmError
            If the pose names the base joint, leaves a joint's limits, or is singular
            (sigma_min(J) < 1e-3; on a passive base, of J*), naming the rank.
        """
        experiment = experiment if experiment is not None else Experiment()
        p = self.default_parameters if p is None else np.asarray(p, dtype=float)
        named, source = {}, "auto"
        for where, table in (("params", self.initial), ("experiment", experiment.initial_joints)):
            if table:
                named.update(table)
                source = where
        for base_name in self.base_joints:
            if base_name in named:
                raise InvalidValue(f"the start pose names the base joint {base_name!r}, which starts at static "
                                  "equilibrium (use initial_base_offset)")
        for joint in named:
            if joint not in self.joint_names:
                raise InvalidValue(f"the start pose names {joint!r}, which is not a joint{nearest(joint, self.joint_names)} "
                                   f"({', '.join(self.joint_names)})")
        bounded = np.isfinite(self.lower) & np.isfinite(self.upper)
        span = np.array([np.pi if kind.startswith("R") else 0.5 for kind in self.joint_types])
        lo = np.where(bounded, self.lower, -span)
        hi = np.where(bounded, self.upper, span)
        shrunk_lo, shrunk_hi = lo + POSE_MARGIN * (hi - lo), hi - POSE_MARGIN * (hi - lo)
        q = np.where(bounded, 0.5 * (self.lower + self.upper), 0.0)
        q[list(self.bases)] = 0.0
        for joint, value in named.items():
            q[self.joint_names.index(joint)] = value
        free = [i for i, name in enumerate(self.joint_names) if i not in self.bases and name not in named]
        sigma = self._singular_values(q[None, :], p)[0]
        if free and sigma[-1] < POSE_REGULARITY * sigma[0]:
            draws = np.repeat(q[None, :], POSE_SAMPLES, axis=0)
            rng = np.random.default_rng(POSE_SEED)
            draws[:, free] = rng.uniform(shrunk_lo[free], shrunk_hi[free], (POSE_SAMPLES, len(free)))
            sigmas = self._singular_values(draws, p)
            best = int(np.argmax(sigmas[:, -1]))
            q, sigma = draws[best], sigmas[best]
        for i, name in enumerate(self.joint_names):
            if i not in self.bases and bounded[i] and not (self.lower[i] <= q[i] <= self.upper[i]):
                raise InvalidValue(f"the start pose puts {name} at {q[i]:g}, outside its limits "
                                  f"[{self.lower[i]:g}, {self.upper[i]:g}]")
        arm = {n: float(q[i]) for i, n in enumerate(self.joint_names) if i not in self.bases}
        if sigma[-1] < POSE_SINGULAR:
            which = ("J* = J_a - J_p M_pp^-1 M_pa (the passive base's coupling Jacobian)" if self.passive_joints
                     else "J")
            rank = int(np.sum(sigma >= POSE_SINGULAR))
            raise InvalidValue(f"the start pose is singular: {which} has rank {rank} < {self.m} there, sigma_min = "
                              f"{sigma[-1]:.3g} < {POSE_SINGULAR:g} (at {', '.join(f'{n} = {x:.4g}' for n, x in arm.items())})")
        return StartPose(arm, source, float(sigma[-1]), float(sigma[0]))

    def rk4_dt_bound(self, q: np.ndarray | None = None, p: np.ndarray | None = None,
                     experiment: Experiment | None = None) -> float:
        """The largest RK4 step (s) the plant's springs and dampers allow at pose ``q``
        (:func:`oscarm.stability.rk4_stable_dt`, with the plant's M, K and D; inf without them).

        In continuous mode the controller acts in every RK4 stage, so the springs and dampers
        of actuated coordinates it cancels (``cancel_spring``, ``cancel_damper``) are not the
        plant's there; in sampled mode the held effort cancels them only as they were at the
        sample, and they count.

        Parameters
        ----------
        q : ndarray, shape (nq,), optional
            The pose, model order (m, rad). Default: where ``experiment``'s run starts (the
            start pose, the base at rest where its springs hold it).
        p : ndarray, shape (n_parameters,), optional
            The plant's parameters (default: :attr:`default_parameters`).
        experiment : Experiment, optional
            Whose start and mode (default: the default experiment's).
        """
        return rk4_stable_dt(*self._rk4_plant(q, p, experiment))

    def _rk4_plant(self, q, p, experiment) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(M, K, D) of :meth:`rk4_dt_bound`: the plant's at ``q``, less what the controller
        cancels in every RK4 stage."""
        experiment = self.resolve(experiment)
        p = self.default_parameters if p is None else np.asarray(p, dtype=float)
        if q is None:  # the run's own start state (cached for the run that follows)
            q = self._prepare(experiment, p[None, :])["s0"][0, self.layouts["state"]["q"]]
        q = np.asarray(q, dtype=float)
        M = _reference_call(self.model, "M", q[None, :], p).reshape(self.nq, self.nq)
        K, D = (_reference_call(self.model, name, p).reshape(self.nq, self.nq).copy() for name in ("K", "D"))
        if experiment.mode == "continuous":
            actuated = [i for i, j in enumerate(self.joint_names) if j not in self.passive_joints]
            if experiment.cancel_spring:
                K[actuated] = 0.0
            if experiment.cancel_damper:
                D[actuated] = 0.0
        return M, K, D

    def _singular_values(self, q: np.ndarray, p: np.ndarray) -> np.ndarray:
        """Singular values (descending) at each row of q of the Jacobian the controller inverts: J,
        or on a passive base the coupling Jacobian J*; shape (n, m), 0 beyond the actuated
        coordinates' count."""
        P = np.repeat(np.atleast_2d(p), q.shape[0], axis=0)
        J = _reference_call(self.model, "J", q, P).reshape(q.shape[0], self.m, self.nq)
        passive = [self.joint_names.index(j) for j in self.passive_joints]
        if passive:
            # What the controller inverts on a passive base: J* = J_a - J_p M_pp^-1 M_pa.
            active = [i for i in range(self.nq) if i not in passive]
            M = _reference_call(self.model, "M", q, P).reshape(q.shape[0], self.nq, self.nq)
            X = np.linalg.solve(M[:, passive][:, :, passive], M[:, passive][:, :, active])
            J = J[:, :, active] - J[:, :, passive] @ X
        sigma = np.linalg.svd(J, compute_uv=False)
        # Fewer actuated coordinates than task axes: the missing singular values are 0 (rank < m).
        return np.pad(sigma, ((0, 0), (0, max(0, self.m - sigma.shape[1]))))

    def resolve(self, experiment: Experiment | None = None) -> Experiment:
        """The experiment with this model's defaults filled in (:meth:`Experiment.resolve`)."""
        return (check_experiment(experiment) if experiment is not None else Experiment()).resolve(self.task_axes,
                                                                                                  self.effort)

    def bind(self, experiment: Experiment | None = None, p_plant: np.ndarray | None = None) -> "BoundLoop":
        """This kernel with a fixed experiment (and plant): what the tuning drivers take."""
        return BoundLoop(self, experiment, p_plant)

    def stability(self, gains: Gains | None, experiment: Experiment) -> LoopStability:
        """The nominal outer loop's stability per design and task axis: Jury's test of the
        sampled loop, Routh's and RK4's at dt of the continuous one
        (:func:`oscarm.stability.loop_stability`).

        Parameters
        ----------
        gains : Gains or None
            The designs (None: the default gains; ignored by Ziegler-Nichols).
        experiment : Experiment
            Its controller, mode, T and delay decide the loop.

        Returns
        -------
        oscarm.stability.LoopStability
            ``stable`` and ``radius``, shape (n, m).
        """
        experiment = self.resolve(experiment)
        return loop_stability(experiment, self._gains(gains, experiment), self.m)

    def _gains(self, gains: Gains | None, experiment: Experiment) -> Gains | None:
        if experiment.controller == "zn":
            return gains if isinstance(gains, Gains) else None
        gains = gains if gains is not None else Gains.default(self.m)
        if not isinstance(gains, Gains):
            raise InvalidType(f"gains is a Gains (got {type(gains).__name__}): Gains.of(Kp, Kd, Ki)")
        if gains.m != self.m:
            raise InvalidValue(f"gains have {gains.m} axes; the task has {self.m} ({', '.join(self.task_axes)}): "
                               f"Gains.of(Kp, Kd, Ki, m={self.m})")
        return gains

    def gain_array(self, gains: Gains | None, experiment: Experiment, allow_unstable: bool = False) -> np.ndarray:
        """The kernel's gain input, shape (n, 3 m), after the checks of Eq. 22 and of the loop
        as simulated (:meth:`stability`: Jury for a sampled one), unless ``allow_unstable``."""
        m = self.m
        gains = self._gains(gains, experiment)
        if experiment.controller == "zn":
            g = np.array([experiment.zn_ku] * m + [experiment.zn_tu] * m + [experiment.zn_N] * m)[None, :]
            array = g if gains is None else np.repeat(g, gains.n, axis=0)
        else:
            gains.check(allow_unstable, self.task_axes)
            array = np.ascontiguousarray(gains.as_array())
        if not allow_unstable:
            check_stability(loop_stability(experiment, gains, m), experiment, self.task_axes)
        return array

    def excitation(self, experiment: Experiment, p_plant: np.ndarray | None = None) -> Excitation | None:
        """The streamed excitation of ``experiment`` on this kernel's base (None for the kinds the
        kernel computes itself), its data read and checked (:mod:`oscarm.runtime.excitation`).

        ``p_plant``: the plant's parameters (the sea's dispersion uses their gravity; default
        the kernel's)."""
        if experiment.disturbance not in STREAMED_DISTURBANCES:
            return None
        values = dict(self.baked_parameters)  # the file's values (a baked kernel's own)
        if self.parametric and p_plant is not None:
            values.update(zip(self.parameter_names, np.asarray(p_plant, float)))
        base = BaseGeometry(joints=self.base_joints, revolute=tuple(self.joint_types[b].startswith("R") for b in self.bases),
                            axes=self.base_axes, gravity_direction=self.gravity_direction,
                            gravity=float(values[self.gravity_parameter]), rao=dict(self.rao))
        return Excitation(experiment, base)

    def _prepare(self, experiment: Experiment, p_plant: np.ndarray) -> dict:
        """Initial state, reference and configuration for each plant parameter set (cached; a
        CSV excitation is read again when its file has changed since)."""
        key = (experiment, p_plant.tobytes(), _file_state(experiment.disturbance_file))
        cached = self._prepared  # read once: another thread may replace it
        if cached and cached[0] == key:
            return cached[1]
        nq, m, bases, model = self.nq, self.m, list(self.bases), self.model
        factors = np.array([experiment.model_error.get(name, 1.0) for name in self.parameter_names])
        p_ctrl = p_plant * factors
        pose = self.start_pose(experiment, p_plant[0])
        q0 = np.zeros(nq)
        for joint, value in pose.q0.items():
            q0[self.joint_names.index(joint)] = value
        rows = p_plant.shape[0]
        q0 = np.repeat(q0[None, :], rows, axis=0)
        x_eq = static_equilibrium(model, q0, p_plant, bases)  # (rows, nb): what base motion is measured from
        excitation = self.excitation(experiment, p_plant[0])
        # The base starts at rest where its springs hold it at t = 0: under a streamed
        # excitation's forces and toward its anchors' positions then (a sea's anchors start
        # displaced), so that the run begins without a jolt the data do not hold.
        start = x_eq
        if excitation:
            channels = excitation.at(0.0)
            nb = len(bases)
            if np.any(channels[:2 * nb] != 0):
                K_bb = _reference_call(model, "K", p_plant)[:, bases][:, :, bases]  # each row its own springs
                load = channels[:nb] + np.einsum("nij,j->ni", K_bb, channels[nb:2 * nb])
                start = static_equilibrium(model, q0, p_plant, bases, load)
        q0[:, bases] = start + self.base_vector(experiment.initial_base_offset)
        for k, base in enumerate(bases):
            lo, hi = self.lower[base], self.upper[base]
            outside = ~((np.isnan(lo) | (q0[:, base] >= lo)) & (np.isnan(hi) | (q0[:, base] <= hi)))
            if outside.any():
                # The base would start beyond its travel: a spring too soft for the mass it carries
                # (or an offset too large), which a run would only report as diverged at t = 0.
                row = int(np.argmax(outside))
                unit = "rad" if self.joint_types[base].startswith("R") else "m"
                raise InvalidValue(f"the base joint {self.joint_names[base]} would start at {q0[row, base]:.4g} {unit} "
                                   f"(static equilibrium {start[row, k]:.4g} {unit} + initial_base_offset), outside its "
                                   f"URDF limits [{lo:g}, {hi:g}] {unit}: stiffen the spring, lighten the load or widen "
                                   "the limits")
        v0 = np.zeros((rows, nq))
        v0[:, bases] = self.base_vector(experiment.initial_base_velocity)
        H0, R0 = task_start(model, self.task_axes, q0, p_plant)
        H0_ctrl = task_start(model, self.task_axes, q0, p_ctrl, R0)[0] if model.parametric else H0
        state = {"q": q0, "v": v0, "eps": np.zeros((rows, m)), "yf": H0_ctrl, "q_prev": q0, "v_prev": v0}
        s0 = np.hstack([state[name] for name in self.layouts["state"].names])
        reference = {"H0": H0, "step": np.broadcast_to(np.asarray(experiment.step, float), (rows, m)),
                     "move_time": np.full((rows, 1), experiment.move_time),
                     "circle_radius": np.full((rows, 1), experiment.circle_radius),
                     "circle_period": np.full((rows, 1), experiment.circle_period), "R0": R0}
        ref = np.hstack([reference[name] for name in self.layouts["ref"].names])
        C = self.layouts["cfg"]
        options = np.concatenate([np.broadcast_to(np.asarray(0.0 if name == "x_eq" else getattr(experiment, name), float),
                                                  (size,)) for name, size in C.blocks])
        cfg = np.tile(options, (rows, 1))
        cfg[:, C["x_eq"]] = x_eq
        N = experiment.n_samples
        if experiment.noise_std > 0:
            rng = np.random.default_rng(experiment.noise_seed)
            w = experiment.noise_std * rng.standard_normal((N + 1, self.layouts["w"].size))
        else:
            w = np.zeros((1, self.layouts["w"].size))
        exc = excitation_stream(excitation, experiment) if excitation else np.zeros((1, 0))
        one = rows == 1
        prepared = {
            "rows": rows, "s0": s0, "x_eq": x_eq if len(bases) > 1 else x_eq[:, 0], "H0": H0, "pose": pose,
            "excitation": excitation.provenance if excitation else {"kind": experiment.disturbance},
            "inputs": {"w": w, "exc": exc, "p_plant": p_plant[0] if one else p_plant,
                       "p_ctrl": p_ctrl[0] if one else p_ctrl, "ref": ref[0] if one else ref, "cfg": cfg[0] if one else cfg},
        }
        self._prepared = (key, prepared)
        return prepared

    def run(self, gains: Gains | None = None, experiment: Experiment | None = None, *, p_plant: np.ndarray | None = None,
            p_ctrl: np.ndarray | None = None, store_trajectories: bool = True, allow_unstable: bool = False,
            allow_large: bool = False, nthreads: int | None = None, path: str = "fast",
            progress: bool = False) -> SimulationResult:
        """Run an experiment for a batch of gain designs.

        Parameters
        ----------
        gains : Gains, optional
            Outer-loop gains per design (default: Kp = 40, Kd = 10, Ki = 0 on every axis).
            Ignored by the ZN controller, whose gains come from ``experiment.zn_*`` (one
            design per row of ``gains`` if given).
        experiment : Experiment, optional
            What to run (default ``Experiment()``); its structural key must be the kernel's.
        p_plant : ndarray, optional
            Plant parameters, shape (n_parameters,) or (n, n_parameters) for one set per
            design, in :attr:`parameter_names` order (default: :attr:`default_parameters`).
            The controller's model follows it, scaled by ``experiment.model_error``.
        p_ctrl : ndarray, optional
            The controller's model per design, shape (1 or n, n_parameters) (ACCTC Monte
            Carlo), in place of the plant's parameters scaled by ``experiment.model_error``.
        store_trajectories : bool, default True
            Keep the trajectories; False keeps only the metrics (for large sweeps).
        allow_unstable : bool, default False
            Run designs that violate the Routh condition (Eq. 22) instead of refusing them.
        allow_large : bool, default False
            Run beyond the bounds of one run: stored trajectories of more than
            :data:`MAX_TRAJECTORY_BYTES` (min(4 GiB, RAM / 4)) and more than
            :data:`~oscarm.experiment.MAX_SUBSTEPS` RK4 sub-steps (T / dt) per sample.
        nthreads : int, optional
            Threads, 1 to :func:`oscarm.checks.max_threads` (default: all cores).
        path : {"fast", "scalar", "reference"}, default "fast"
            The compiled driver: the emitted step 8 designs per vector, the remainder one at a
            time (``"fast"``; bit-identical to ``"scalar"``, which runs every design one at a
            time), or CasADi's generated step (``"reference"``, in a kernel generated with
            ``reference_path=True`` only).
        progress : bool, default False
            Show a progress bar of simulated samples on stderr while the compiled loop runs
            (in a thread; results are identical).

        Returns
        -------
        SimulationResult

        Raises
        ------
        InvalidValue
            Beyond a bound of one run without ``allow_large`` (before any work), or for a
            thread count out of range (:class:`~oscarm.errors.InvalidType` for one that is not
            an integer).
        """
        for flag, value in (("store_trajectories", store_trajectories), ("allow_unstable", allow_unstable),
                            ("allow_large", allow_large), ("progress", progress)):
            boolean(value, flag)  # "no" is not False
        experiment = self.resolve(experiment)
        self.check(experiment)
        if nthreads is not None:
            nthreads = thread_count(nthreads)
        check_substeps(experiment, allow_large)
        if p_plant is not None or p_ctrl is not None:
            self.require_parametric("p_plant and p_ctrl are refused: they set the parameters at run time")
        if path == "reference" and path not in self._drivers:
            raise InvalidValue(f"{self.folder.name} was built without the reference path (CasADi's generated step): "
                               "generate it with reference_path=True (`oscarm generate --closed-loop --reference-path`)")
        if path not in self._drivers:
            raise InvalidValue(f"unknown simulation path {path!r} (one of fast, scalar, reference)")
        names, m = self.parameter_names, self.m
        gain_array = self.gain_array(gains, experiment, allow_unstable)
        n = gain_array.shape[0]
        p_plant = self.default_parameters[None, :] if p_plant is None else _parameter_rows(p_plant, "p_plant")
        if p_plant.ndim != 2 or p_plant.shape[1] != len(names):
            raise InvalidValue(f"p_plant needs {len(names)} columns ({', '.join(names)})")
        _check_finite(p_plant, "p_plant", names)
        self._check_parameters(p_plant, "p_plant")
        if p_plant.shape[0] not in (1, n):
            if n == 1:
                n = p_plant.shape[0]
                gain_array = np.repeat(gain_array, n, axis=0)
            else:
                raise InvalidValue(f"p_plant has {p_plant.shape[0]} rows for {n} designs")
        self.check_memory(n, experiment, store_trajectories, allow_large)  # before any work
        prep = self._prepare(experiment, np.ascontiguousarray(p_plant))
        s0 = prep["s0"] if prep["rows"] == n else np.repeat(prep["s0"], n, axis=0)
        inputs = dict(prep["inputs"], gains=gain_array)
        if p_ctrl is not None:
            if experiment.controller == "zn":
                raise InvalidValue("p_ctrl per design is for the CCTC/ACCTC controller")
            p_ctrl = np.ascontiguousarray(_parameter_rows(p_ctrl, "p_ctrl"))
            if p_ctrl.ndim != 2 or p_ctrl.shape[1] != len(names) or p_ctrl.shape[0] not in (1, n):
                raise InvalidValue(f"p_ctrl must have shape (1 or {n}, {len(names)})")
            _check_finite(p_ctrl, "p_ctrl", names)
            self._check_parameters(p_ctrl, "p_ctrl")
            inputs["p_ctrl"] = p_ctrl if p_ctrl.shape[0] > 1 else p_ctrl[0]
        N = experiment.n_samples
        metrics_raw, obs, states = self._call(s0, inputs, experiment, store_trajectories, nthreads, path, progress)
        metrics = self._metrics(metrics_raw, experiment)
        if metrics["diverged"].any():
            self._explain_divergence(experiment, s0, p_plant, metrics)
        trajectories = {}
        if store_trajectories:
            # Read-only at the source: the result's arrays are views that cannot be made writable.
            obs.flags.writeable = False
            states.flags.writeable = False
            O, S = self.layouts["obs"], self.layouts["state"]
            trajectories = {"H": obs[:, :, O["H"]], "Hd": obs[:, :, O["Hd"]], "e": obs[:, :, O["e"]],
                            "tau": obs[:, :, O["tau"]],
                            "base": obs[:, :, O["base"]] if len(self.bases) > 1 else obs[:, :, O["base"].start],
                            "q": states[:, :, S["q"]], "v": states[:, :, S["v"]]}
        return SimulationResult(
            experiment=experiment,
            gains=gain_array,
            joint_names=self.joint_names,
            task_axes=self.task_axes,
            t=np.arange(N + 1) * experiment.T,
            metrics=metrics,
            x_eq=np.broadcast_to(prep["x_eq"], (n, *prep["x_eq"].shape[1:])).copy(),
            H0=np.broadcast_to(prep["H0"], (n, m)).copy(),
            provenance={"kernel": str(self.folder), "kernel_hash": self.hash, "model": self.manifest["model"],
                        "variant": "parametric" if self.parametric else "baked",
                        "parameters": dict(zip(names, p_plant[0].tolist())) if self.parametric else dict(self.baked_parameters),
                        "parameter_sets": p_plant.shape[0],
                        "path": path, "q0": dict(prep["pose"].q0), "q0_source": prep["pose"].source,
                        "base_joints": list(self.base_joints), "passive_joints": list(self.passive_joints),
                        "excitation": prep["excitation"],
                        "base_units": {j: "rad" if self.joint_types[b].startswith("R") else "m"
                                       for j, b in zip(self.base_joints, self.bases)},
                        "versions": self.versions, "build": self.build_record},
            **trajectories,
        )

    def _explain_divergence(self, experiment: Experiment, s0: np.ndarray, p_plant: np.ndarray, metrics: dict) -> None:
        """Warn of the causes of divergence a run can recognise, each a possible cause named with
        the experiment field that would remove it, for a rerun to confirm: a dt beyond the RK4
        step the plant's springs and dampers allow (:meth:`_warn_if_rk4_limited`), and a
        redundant arm's self-motion, which Eq. 19 leaves undamped, reaching an arm joint's limit.
        Attributed to the caller's line (:func:`oscarm.errors.warn`), so Python's filter says
        each once per place and cause, whatever the verb (simulate, sweep, tune, grid,
        montecarlo)."""
        diverged = metrics["diverged"]
        # A dt beyond RK4's bound first: where it holds, the self-motion is not the likelier cause
        # (null-space damping then makes a TIAGo arm's too-damped wrist diverge sooner).
        if self._warn_if_rk4_limited(experiment, s0, p_plant, diverged):
            return
        base = set(self.base_joints)
        arm = [j for j in self.joint_names if j not in base]
        at_limit = [joint for kind, _, joint in (str(r).partition(":") for r in metrics["diverged_reason"][diverged])
                    if kind == "joint_limit" and joint not in base]
        if at_limit and experiment.null_space_gain == 0 and len(arm) > self.m:
            warn(f"{at_limit[0]} left its limits on a redundant arm ({len(arm)} arm joints for {self.m} task axes) with "
                 "null_space_gain = 0, whose self-motion Eq. 19 leaves undamped, a possible cause: rerun with "
                 "null_space_gain = 10, say (--null-space-gain, or null_space_gain in an experiment file's "
                 "[experiment]), to confirm")

    def _warn_if_rk4_limited(self, experiment: Experiment, s0: np.ndarray, p_plant: np.ndarray,
                             diverged: np.ndarray) -> bool:
        """The RK4 part of :meth:`_explain_divergence`: where dt is beyond the step the plant's
        springs and dampers allow at the diverged designs' start state (:meth:`rk4_dt_bound`),
        a step to rerun at, and the joint that moves most in the limiting mode. A possible cause
        only: in continuous mode the dampers and springs the controller cancels in every RK4
        stage are left out of the bound; held efforts (sampled mode) cancel them at the sample,
        which holds on some plants (an xArm7 at 1 ms) and not on others (the 2R with a damped
        elbow), so there they count. Whether it warned."""
        rows = np.flatnonzero(diverged)
        _, first = np.unique(p_plant[rows % p_plant.shape[0]], axis=0, return_index=True)
        q = self.layouts["state"]["q"]
        # A few distinct plants suffice: one M per plant, not per design (a Monte Carlo batch).
        plants = [self._rk4_plant(s0[rows[i], q], p_plant[rows[i] % p_plant.shape[0]], experiment)
                  for i in np.sort(first)[:RK4_HINT_PLANTS]]
        try:
            bounds = [rk4_stable_dt(*plant) for plant in plants]
        except np.linalg.LinAlgError:  # M singular at that pose: no bound to speak of; the result stands
            return False
        bound = min(bounds)
        if experiment.dt <= bound:
            return False
        M, K, D = plants[int(np.argmin(bounds))]
        at, mode = rk4_limiting_mode(M, K, D)
        joint = self.joint_names[at]
        if abs(mode.imag) > abs(mode.real):
            soften = f"a softer spring on {joint}"
        elif D[at, at] > 0:  # a damper's mode, fast as D / M: the bound grows as the damping falls
            unit = "N m s/rad" if self.joint_types[at].startswith("R") else "N s/m"
            soften = (f"less damping on {joint} (below about {0.9 * D[at, at] * bound / experiment.dt:.2g} {unit} for "
                      "this dt; a [dampers] entry for it replaces the URDF's)")
        else:  # a mode the joint takes part in without a damper of its own
            soften = "less damping on the joints coupled to it (a [dampers] entry replaces a URDF's)"
        # A step the experiment accepts: T an integer multiple of it, 10 % inside the bound.
        k = int(np.ceil(experiment.T / (0.9 * bound)))
        large = (f", with allow_large past {MAX_SUBSTEPS} sub-steps a sample (simulate --allow-large; sweeps and "
                 "tuning take no more), or a shorter T" if k > MAX_SUBSTEPS else "")
        warn(f"dt = {experiment.dt:.3g} s is beyond the {bound:.3g} s RK4 allows for this plant's fastest spring or "
             f"damper mode, mostly {joint}'s (M, K, D at the start pose), a possible cause of the divergence: rerun "
             f"with dt = T/{k} = {experiment.T / k:.12g} s (--dt, or dt in an experiment file's "
             f"[experiment]){large}, or with {soften}, to confirm")
        return True

    def require_parametric(self, what: str) -> None:
        """Refuse, in one line naming why the kernel is baked, what needs the parameters as a
        run-time input (``what``: e.g. "montecarlo draws the controller's model per design").

        Raises
        ------
        InvalidValue
            For a baked kernel.
        """
        if not self.parametric:
            raise InvalidValue(f"{what}, which needs a parametric kernel; this one is baked: {self.baked_because}")

    def _check_parameters(self, p: np.ndarray, what: str) -> None:
        """Refuse a parameter row out of its kind's range (a negative mass, ...), as the parameter
        files are checked: the kernel would return normal-looking numbers for it."""
        for k, row in enumerate(p):
            at = f"{k}, " if p.shape[0] > 1 else ""
            for value, name in zip(row, self.parameter_names):
                in_kind_range(float(value), self.parameter_kinds[name], f"{what}[{at}{name}]")

    def memory_bytes(self, n_designs: int, experiment: Experiment, store_trajectories: bool = True) -> int:
        """Bytes a run holds that grow with its horizon: the stored trajectories (states and
        observations of N + 1 samples per design) and the measurement-noise draws.

        Parameters
        ----------
        n_designs : int
            Designs in the batch.
        experiment : Experiment
            Its ``n_samples`` (N) counts, and whether it has noise.
        store_trajectories : bool, default True
            Whether the trajectories are kept.

        Returns
        -------
        int
            n_designs (N + 1) (observations + states) 8 bytes if stored, plus (N + 1) 2 nq 8 bytes
            of noise if ``noise_std > 0``, as the drivers and the noise draw allocate them.
        """
        samples = experiment.n_samples + 1
        size = n_designs * samples * (self.layouts["obs"].size + self.layouts["state"].size) * 8 if store_trajectories else 0
        if experiment.noise_std > 0:
            size += samples * self.layouts["w"].size * 8
        if experiment.disturbance in STREAMED_DISTURBANCES:
            size += (2 * experiment.n_samples * experiment.substeps + 1 + SPARE_ROWS) * len(self.base_joints) * 3 * 8
        return size

    def check_memory(self, n_designs: int, experiment: Experiment, store_trajectories: bool = True,
                     allow_large: bool = False) -> None:
        """Refuse, in one line, a run that would hold more than :data:`MAX_TRAJECTORY_BYTES`
        (:meth:`memory_bytes`) unless allowed. Metrics alone take constant memory: a long horizon
        without stored trajectories or noise is never refused.

        Parameters
        ----------
        n_designs : int
            Designs in the batch.
        experiment : Experiment
            What runs (its N samples).
        store_trajectories : bool, default True
            Whether the trajectories are kept.
        allow_large : bool, default False
            Accept any size.

        Raises
        ------
        InvalidValue
            If :meth:`memory_bytes` exceeds the bound and ``allow_large`` is False.
        """
        size, bound = self.memory_bytes(n_designs, experiment, store_trajectories), MAX_TRAJECTORY_BYTES
        if size > bound and not allow_large:
            if store_trajectories:
                held = f"the trajectories of {n_designs} designs x {experiment.n_samples + 1} samples"
                advice = "keep only the metrics (store_trajectories=False; oscarm simulate without --out), "
            else:
                held, advice = f"the measurement noise of {experiment.n_samples + 1} samples", ""
            raise InvalidValue(
                f"storing {held} needs {size / 1e9:.1f} GB (bound {bound / 1e9:.1f} GB, min(4 GiB, RAM / 4)): {advice}"
                "shorten the horizon, or pass allow_large=True (oscarm simulate --allow-large)")

    def _call(self, s0: np.ndarray, inputs: dict[str, np.ndarray], experiment: Experiment, store: bool,
              nthreads: int | None, path: str, progress: bool):
        """Run a driver; returns (metrics, obs or None, states or None)."""
        n = s0.shape[0]
        n_samples, T = experiment.n_samples, experiment.T
        nobs, ns = self.layouts["obs"].size, self.layouts["state"].size
        count = len(self._inputs)
        ptrs = (ctypes.c_void_p * count)()
        s_design = (ctypes.c_longlong * count)()
        s_sample = (ctypes.c_longlong * count)()
        keep = []
        for j, name in enumerate(self._inputs):
            a = np.ascontiguousarray(inputs[name], dtype=float)
            size = self.layouts[name].size
            if name != "exc" and a.shape[-1] != size:
                raise InvalidValue(f"closed loop input {name} must have {size} columns, got {a.shape}")
            if name == "exc":
                # The excitation at every RK4 stage time i dt/2 (oscarm.runtime.excitation): each
                # sample advances 2 T/dt stage times, its sub-steps read 3 of them each.
                if size:
                    times = 2 * n_samples * experiment.substeps + 1 + SPARE_ROWS
                    if a.shape != (times, size // 3):
                        raise InvalidValue(f"the excitation stream must have shape ({times}, {size // 3}), got {a.shape}")
                    s_sample[j] = 2 * experiment.substeps * (size // 3)
                keep.append(a)
                ptrs[j] = a.ctypes.data
                continue
            if a.ndim == 2 and name == "w":
                if a.shape[0] not in (1, n_samples + 1):
                    raise InvalidValue("measurement noise must have one row per sample")
                s_sample[j] = size if a.shape[0] > 1 else 0
            elif a.ndim == 2:
                if a.shape[0] != n:
                    raise InvalidValue(f"closed loop input {name} has {a.shape[0]} rows for {n} designs")
                s_design[j] = size
            keep.append(a)
            ptrs[j] = a.ctypes.data
        s0 = np.ascontiguousarray(s0, dtype=float)
        metrics = np.empty((n, self.layouts["metrics"].size))
        obs = np.empty((n, n_samples + 1, nobs)) if store else None
        states = np.empty((n, n_samples + 1, ns)) if store else None
        job = LoopArgs(
            n_designs=n, n_samples=n_samples, T=T, substeps=experiment.substeps, dt=experiment.dt,
            s0=s0.ctypes.data, s0_stride=ns,
            inputs=ctypes.addressof(ptrs), stride_design=ctypes.addressof(s_design),
            stride_sample=ctypes.addressof(s_sample),
            obs_out=None if obs is None else obs.ctypes.data, state_out=None if states is None else states.ctypes.data,
            metrics=metrics.ctypes.data, window_start=n_samples - n_samples // 10 + 1, progress=None,
            nthreads=nthreads or os.cpu_count() or 1,
        )
        driver = self._drivers[path]

        def call(counter=None):
            job.progress = counter
            return driver(ctypes.byref(job))

        total = n * (n_samples + 1)
        rc = _run_interruptible(call, total, progress) if progress or total > INTERRUPTIBLE_SAMPLES else call()
        if rc:
            raise OscarmError("the compiled closed loop failed")
        return metrics, obs, states

    def diverged_reason(self, code: float) -> str:
        """The name of a divergence code: "" (none), "nan", "base_bound:<base joint>" or
        "joint_limit:<joint>"."""
        code = int(code)
        if code == DIVERGED_NONE:
            return ""
        if code == DIVERGED_NAN:
            return "nan"
        if code < DIVERGED_JOINT:
            raise InternalError(f"the kernel reported the unknown divergence code {code}")
        if code >= DIVERGED_JOINT + self.nq:
            return f"base_bound:{self.base_joints[code - DIVERGED_JOINT - self.nq]}"
        return f"joint_limit:{self.joint_names[code - DIVERGED_JOINT]}"

    def base_vector(self, value) -> np.ndarray:
        """An initial base offset or velocity per base joint: a number acts on the excited joint
        (the others 0), a sequence gives one per base joint."""
        if np.ndim(value) == 0:
            out = np.zeros(len(self.bases))
            out[self.base_joints.index(self.base_excited)] = float(value)
            return out
        return np.asarray(value, dtype=float)  # its length checked by check (Experiment.check_base)

    def _metrics(self, raw: np.ndarray, experiment: Experiment) -> dict[str, np.ndarray]:
        """The metrics vector per design, split by the manifest's metrics layout."""
        out = {name: raw[:, sl].copy() for name, sl in self.layouts["metrics"].slices().items()}
        for name in ("base_rms", "base_peak", "diverged_at") if len(self.bases) == 1 else ("diverged_at",):
            out[name] = out[name][:, 0]
        out["diverged"] = out["diverged"][:, 0] == 1
        out["diverged_reason"] = np.array([self.diverged_reason(code) for code in out["diverged_reason"][:, 0]])
        no_step = np.abs(np.asarray(experiment.step)) == 0
        if experiment.reference == "circle":
            no_step[:] = True
        for name in ("settling_time", "overshoot"):
            out[name][:, no_step] = np.nan
        return out


#: The keywords of :meth:`ClosedLoop.run` a :meth:`BoundLoop.run` passes on (its experiment and
#: p_plant are the bound ones).
_RUN_OPTIONS = frozenset({"p_ctrl", "store_trajectories", "allow_unstable", "allow_large", "nthreads", "path",
                          "progress"})


class BoundLoop:
    """A :class:`ClosedLoop` with its experiment (and plant) fixed: ``run(gains)`` runs them.

    What the tuning drivers take (:mod:`oscarm.tuning`); :class:`oscarm.simulation.Simulator`
    is one that generates its kernel on demand.

    Parameters
    ----------
    loop : ClosedLoop
        The loaded kernel.
    experiment : Experiment, optional
        What to run (default ``Experiment()``).
    p_plant : ndarray, optional
        The plant's parameters (default: the kernel's :attr:`ClosedLoop.default_parameters`).
    """

    def __init__(self, loop: ClosedLoop, experiment: Experiment | None = None, p_plant: np.ndarray | None = None):
        self.loop = loop
        self.experiment = loop.resolve(experiment)
        loop.check(self.experiment)
        if not loop.parametric:
            p_plant = None  # compiled in
        self.p_plant = loop.default_parameters if p_plant is None else freeze_array(p_plant, dtype=float)
        if self.p_plant.shape != (len(loop.parameter_names),):
            raise InvalidValue(f"p_plant needs {len(loop.parameter_names)} values ({', '.join(loop.parameter_names)})")

    @property
    def task_axes(self) -> tuple[str, ...]:
        """The task axes (the kernel's)."""
        return self.loop.task_axes

    @property
    def joint_names(self) -> tuple[str, ...]:
        """The coordinates, model order (the kernel's)."""
        return self.loop.joint_names

    @property
    def parameter_names(self) -> tuple[str, ...]:
        """The parameters, in input order (the kernel's)."""
        return self.loop.parameter_names

    @property
    def parameter_kinds(self) -> Mapping[str, str]:
        """``mass``, ``length``, ``stiffness``, ... per parameter (the kernel's)."""
        return self.loop.parameter_kinds

    def stability(self, gains: Gains | None = None) -> LoopStability:
        """:meth:`ClosedLoop.stability` with this experiment."""
        return self.loop.stability(gains, self.experiment)

    def with_experiment(self, experiment: Experiment) -> "BoundLoop":
        """The same kernel and plant with another experiment of the same structure."""
        return BoundLoop(self.loop, experiment, self.p_plant)

    def run(self, gains: Gains | None = None, *, p_plant: np.ndarray | None = None, **options) -> SimulationResult:
        """:meth:`ClosedLoop.run` with this experiment and plant (``p_plant`` per design overrides it)."""
        unknown = sorted(set(options) - _RUN_OPTIONS)
        if unknown:
            raise InvalidType(f"run() got an unknown keyword {unknown[0]!r}{nearest(unknown[0], _RUN_OPTIONS)} "
                              f"(it takes p_plant and {', '.join(sorted(_RUN_OPTIONS))})")
        if p_plant is None and self.loop.parametric:
            p_plant = self.p_plant
        return self.loop.run(gains, self.experiment, p_plant=p_plant, **options)


def _file_state(path) -> tuple | None:
    """What tells an edited file from the one read before: size, modification time, inode."""
    if not path:
        return None
    try:
        st = os.stat(path)
    except OSError:
        return None  # reading it will say what is wrong
    return st.st_size, st.st_mtime_ns, st.st_ino


def load_closed_loop(folder) -> ClosedLoop:
    """Load a closed-loop kernel folder (no CasADi, Pinocchio or C compiler needed).

    Parameters
    ----------
    folder : GeneratedModel, str or Path
        The result of :func:`oscarm.generate_closed_loop` (``oscarm generate --closed-loop``),
        or the folder it wrote, here or copied from another machine.

    Returns
    -------
    ClosedLoop

    Raises
    ------
    OscarmError
        If the folder is not a kernel, is corrupt, was built by another version, or was built
        for CPU features this machine lacks.
    """
    return ClosedLoop(getattr(folder, "folder", folder))
