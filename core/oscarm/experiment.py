"""Experiments: what a closed-loop simulation runs, as data (a dataclass, or a TOML file).

An :class:`Experiment` fixes the controller (CCTC, Eq. 19; ACCTC, Eq. 20, through a model
error; or the Ziegler-Nichols PID of Eq. 31), the controller mode, the reference, the base
excitation, the time grid and the optional measurement realism. Gains are *design* inputs: one
experiment is run for a batch of gain designs at once (:class:`Gains`).

This module is neutral: every stage may import it. It is the one place of what the stages
share about an experiment: the default gains (:data:`DEFAULT_GAINS`), Routh's condition
(:func:`routh_stable`, Eq. 22), the Ziegler-Nichols rule (:func:`zn_settings`, Eq. 31) and
which fields shape the generated code (:meth:`Experiment.structural_key`).

Units are SI throughout: metres, radians, seconds, newtons.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

import oscarm.checks as checks
from oscarm.coordinates import ROTATION_AXES
from oscarm.errors import InvalidType, InvalidValue, OscarmError
from oscarm.records import FrozenDict, freeze_array

CONTROLLERS = ("cctc", "zn")
MODES = ("sampled", "continuous")
REFERENCES = ("step", "quintic", "circle")
#: Base excitations: none, the closed forms the kernel computes (Eq. 1's impulse and sine), and
#: the ones it reads as a stream of values at the RK4 stage times (:mod:`oscarm.runtime.excitation`).
STREAMED_DISTURBANCES = ("force", "anchor", "anchor-sines", "sea")
DISTURBANCES = ("none", "impulse", "sine", *STREAMED_DISTURBANCES)
SEA_SPECTRA = ("jonswap", "pm")
PSEUDO_INVERSES = ("pinv", "dls", "dynamic")
#: The closed-loop kernels: the whole step as one straight-line program, or its RK4 stage's work
#: emitted once and called per stage (:mod:`oscarm.symbolic.closed_loop`); "auto" picks by
#: :func:`auto_kernel`.
KERNELS = ("auto", "expanded", "staged")
#: The rule of ``kernel = "auto"``: the staged kernel from this many coordinates on (nq), the
#: expanded one below (BENCHMARKS.md, "The staged kernel"): the paper's 2R (nq = 3) keeps the
#: expanded step, its results as they always were and its small step a few per cent faster;
#: from nq = 4 on the staged kernel compiles 1.7-3x faster and runs within noise of it.
STAGED_FROM_NQ = 4


def auto_kernel(nq: int) -> str:
    """The kernel ``kernel = "auto"`` builds for a model of nq coordinates (:data:`STAGED_FROM_NQ`)."""
    return "staged" if nq >= STAGED_FROM_NQ else "expanded"
#: The step of Tables 1-2 (metres, X and Y from the initial tip position): the least-squares
#: fit of the exact-CCTC error RMS over 2 s at T = 1 ms to the x_j columns of Tables 1 and 2
#: (see the tuning docs). With exact CCTC the error does not depend on the robot model.
TABLE_STEP = (0.0145, 0.0329)
#: The default step per task axis: the Tables 1-2 step on x and y, y's on z (m); none about the
#: rotational axes (rad): the tool holds its start orientation.
DEFAULT_STEP = FrozenDict(x=TABLE_STEP[0], y=TABLE_STEP[1], z=TABLE_STEP[1], rx=0.0, ry=0.0, rz=0.0)
#: The outer-loop gains of every axis unless told otherwise (Kp in 1/s^2, Kd in 1/s, Ki in
#: 1/s^3); Tables 1-2 hold the gains they do not sweep at these values.
DEFAULT_GAINS = FrozenDict(Kp=40.0, Kd=10.0, Ki=0.0)
#: Bounds of one run: samples per design (N = horizon / T), and the same bound on RK4 steps per
#: sample (T / dt), beyond which an experiment is refused as a typo (the counts must also fit the
#: drivers' 64-bit integers) ...
MAX_SAMPLES = 10**10
#: ... and RK4 sub-steps per sample (T / dt) beyond which a run is refused unless asked for
#: (``allow_large=True``, ``--allow-large``): each costs about a sample's work.
MAX_SUBSTEPS = 64
#: Eq. 31's Ziegler-Nichols rule: k_c = 0.6 k_u, T_i = 0.5 t_u, T_d = 0.125 t_u.
ZN_RULE = FrozenDict(kc=0.6, Ti=0.5, Td=0.125)


def zn_settings(ku, tu):
    """Eq. 31: (k_c, T_i, T_d) from the ultimate gain k_u and the ultimate period t_u (s).

    Plain arithmetic, so the generated loop (CasADi symbols), the Python reference loop (numpy
    arrays) and the reports (floats) share this one rule.
    """
    return ZN_RULE["kc"] * ku, ZN_RULE["Ti"] * tu, ZN_RULE["Td"] * tu


def routh_stable(Kp, Kd, Ki) -> np.ndarray:
    """Routh's condition, Eq. 22: kp > 0, kd > 0 and 0 <= ki < kd kp (strict; elementwise).

    Under exact CCTC the task error has the characteristic polynomial
    s^3 + Kd s^2 + Kp s + Ki (Eq. 21), stable exactly when this holds; equality is marginal.
    """
    Kp, Kd, Ki = (np.asarray(x, dtype=float) for x in (Kp, Kd, Ki))
    return (Kp > 0) & (Kd > 0) & (Ki >= 0) & (Ki < Kd * Kp)


#: Experiment fields that take one number, or one per base joint.
PER_BASE_JOINT = ("initial_base_offset", "initial_base_velocity", "base_bound")


@dataclass(frozen=True)
class Experiment:
    """A closed-loop experiment (everything but the gain designs).

    Attributes
    ----------
    controller : {"cctc", "zn"}
        ``"cctc"``: Eq. 19 with the outer-loop PID of Eq. 18 (gains Kp, Kd, Ki per task axis);
        with ``model_error`` or ``estimate`` it is the ACCTC of Eq. 20. ``"zn"``: the outer
        loop is the Ziegler-Nichols PID of Eq. 31 (``zn_ku``, ``zn_tu``, ``zn_N``).
    mode : {"sampled", "continuous"}
        ``"sampled"``: the controller runs every ``T`` seconds and its output is held (zero-order
        hold), as on the paper's rig. ``"continuous"``: the controller is evaluated in every
        RK4 stage (the mode of the analytic checks and the peer benchmarks).
    T : float
        Sampling period in s (metrics are taken at the samples k T, k = 1..N; Eq. 24).
    dt : float
        RK4 step in s; T must be an integer multiple of dt.
    horizon : float
        Simulated time in s; N = round(horizon / T).
    reference : {"step", "quintic", "circle"}
        ``"step"``: Hd jumps by ``step`` at t = 0 (paper 5.2, both axes together).
        ``"quintic"``: a rest-to-rest quintic from H0 to H0 + step over ``move_time``.
        ``"circle"``: a circle of ``circle_radius`` through H0 in the plane of
        ``circle_axes`` (a, b), centre H0 - r e_a, one turn per ``circle_period``, starting
        with the speed of the circle (so Hd is smooth); the other task axes hold H0.
    step : tuple of float, optional
        Offset of the target from the initial tip position, one per task axis: m on a position
        axis, rad on a rotational one (a rotation about that world axis: R_d = Exp(step) R0).
        None (the default): :data:`DEFAULT_STEP` of each task axis (the Tables 1-2 step on x
        and y, 0 rad on rotational axes).
    circle_axes : (str, str), optional
        The task axes of the circle's plane, position axes; None (the default): the first two
        position axes.
    disturbance : {"none", "impulse", "sine"}
        Base excitation f_d(t) (Eq. 1), on the excited base joint (``[base] excited``; a torque, N m,
        on a revolute one): ``"impulse"`` is a force ``disturbance_amplitude`` (N)
        during [``disturbance_time``, ``disturbance_time`` + ``impulse_width``); ``"sine"`` is
        ``disturbance_amplitude`` sin(2 pi ``disturbance_frequency`` t).
        The streamed kinds (:mod:`oscarm.runtime.excitation`, README "Base motion from data"):
        ``"force"`` and ``"anchor"`` read a CSV time series (``disturbance_file``) of forces
        on, or anchor motion of, base joints; ``"anchor-sines"`` moves anchors by
        ``anchor_sines``; ``"sea"`` moves them with a seeded sea state (``sea_*``). The
        controller does not know them unless ``excitation_feedforward``.
    disturbance_file : str, optional
        The CSV of ``"force"`` and ``"anchor"``: header ``t [s],joint,value [UNIT]``.
    anchor_sines : tuple of (str, float, float, float)
        ``(joint, amplitude, frequency, phase)`` per sine of ``"anchor-sines"``: the anchor of
        that base joint moves by amplitude sin(2 pi frequency t + phase); m or rad, Hz, rad.
    sea_spectrum : {"jonswap", "pm"}
        The sea's spectrum: JONSWAP (gamma = 3.3) or Pierson-Moskowitz.
    sea_Hs, sea_Tp : float
        Significant wave height, m, and peak period, s (both > 0).
    sea_seed : int
        Seed of the 200 components' phases.
    sea_heading : float
        Direction the waves travel, rad, in the horizontal plane from its first axis (the world
        x axis when gravity is along z).
    excitation_feedforward : bool
        Tell the controller the streamed excitation (as a motion reference unit measuring the
        deck would): its model's h then includes the anchor's pull K x_a + D xdot_a and the
        forces, so CCTC cancels them (at the sample's time in sampled mode, at each RK4
        stage's in continuous mode). Default False: the excitation is a disturbance.
    initial_base_offset, initial_base_velocity : float or tuple of float
        Initial base displacement from static equilibrium (m) and base velocity (m/s); rad and
        rad/s on a revolute base joint. One number acts on the excited base joint (the others
        start at equilibrium, at rest); a tuple gives one per base joint.
    initial_joints : mapping of str to float
        Start angles (rad) or positions (m) of arm joints by name. Empty (the default): the
        parameter file's ``[initial]`` table, then an automatic regular pose for the joints
        neither names (:meth:`oscarm.runtime.ClosedLoop.start_pose`). The base always starts at
        rest at static equilibrium (plus ``initial_base_offset``): K x + g(x) = 0, or under a
        streamed excitation K (x - x_a(0)) + g(x) = f(0), held by its springs toward the
        anchors' start positions and under its forces at t = 0 (base motion is still measured
        from the equilibrium without them). Stored read-only (a :class:`~oscarm.records.FrozenDict`), as is
        ``model_error``.
    pseudo_inverse : {"pinv", "dls", "dynamic"}
        ``"pinv"``: J+ = J^T (J J^T)^-1 (Eq. 13). ``"dls"``: damped least squares
        J^T (J J^T + lambda^2 I)^-1, with lambda^2 = ``dls_damping``^2 (1 - (s/eps)^2) when s is
        below eps = ``dls_threshold``, else 0; s is the smallest singular value of J for one or
        two task axes, and for three or more the geometric mean of J's singular values,
        det(J J^T)^(1/2m) (never below the smallest, so the damping begins nearer the
        singularity than it would with sigma_min). ``"dynamic"``:
        the dynamically consistent M^-1 J^T (J M^-1 J^T)^-1.
    cancel_spring, cancel_damper : bool
        Whether the controller cancels K x and D xdot (Eq. 19 cancels both).
    null_space_gain : float
        K_n of the optional term (I - J+ J)(-K_n xdot) that damps the self-motion (0: off, as in
        the paper). On a passive base: (I - J*+ J*)(-K_n xdot_a) over the arm's coordinates. The
        projector comes from the exact pseudo-inverse even with ``pseudo_inverse = "dls"``, so
        that the term never reaches the task.
    passive_base : bool
        The base joint has no actuator (False, as in the paper: a force generator pushes it, tau_2
        of Eq. 3). True: the controller commands the arm alone by collocated partial feedback
        linearisation through the coupling Jacobian J* = J_a - J_p M_pp^-1 M_pa (README, "A
        passive base"); the base's effort is exactly 0. ``cancel_spring`` and ``cancel_damper``
        then act on the arm's joints only: the base's spring, damper and weight always enter
        the passive rows h_p.
    base_damping_gain : float
        K_B of the optional base damping through the null space of J* (1/s; 0: off; for a
        passive base under an arm with more coordinates than task axes): q_dd_a += N* z with
        N* = I - J*+ J* and z = (M_pa N*)+ M_pp K_B xdot_p, which adds -K_B xdot_p to the base's
        acceleration as far as M_pa N* allows and leaves the task untouched (J* N* = 0).
    zn_ku, zn_tu, zn_N : float
        Ultimate gain, ultimate period (s) and derivative filter constant of Eq. 31.
    model_error : mapping of str to float
        ACCTC: the controller's model uses each named parameter scaled by its factor
        (e.g. ``{"m2": 1.2, "Kb": 0.9}``); the plant keeps the true values.
    estimate : {"model", "paper-printed", "paper-corrected"}
        The controller's model: oscarm's own (default), or the paper's printed closed-form
        terms of Section 2.1 as printed or as corrected (default model only).
    quantization : float
        Encoder resolution for every joint measurement (m or rad per count; 0: exact).
    noise_std : float
        Standard deviation of white measurement noise on q and v (same units; 0: none).
    noise_seed : int
        Seed of the measurement noise: the draws are ``noise_std *
        numpy.random.default_rng(noise_seed).standard_normal((n_samples + 1, 2 nq))``, one row
        [on q, on v] per sample, the same for every design of a batch. Noise is added first,
        then q is quantised.
    torque_limit : float, sequence of float or "urdf"
        Symmetric saturation of the actuators, N or N m (inf: none): one value for all, one per
        actuator in model order (the base's force included), or ``"urdf"``: each joint's URDF
        effort limit (a limit <= 0 meaning none).
    delay : bool
        Controller acts on the previous sample's measurement (one-sample delay).
    base_bound : float or tuple of float
        |x_b - equilibrium| above this (m, or rad on a revolute base joint) flags a design as
        diverged (``base_bound:<joint>``): one number for every base joint, or one per joint.
    kernel : {"auto", "expanded", "staged"}
        The closed-loop kernel's code: ``"expanded"``, the whole step (a sample's controller and
        plant over the four RK4 stages) as one straight-line program; ``"staged"``, each
        stage's work emitted once and called from RK4, a quarter to an eighth of the code and
        of its build time; ``"auto"`` (the default): :func:`auto_kernel` by the model's nq. The
        two agree to rounding (tests/test_kernels.py); the kernel built is recorded in its
        manifest and its hash.
    """

    controller: str = "cctc"
    mode: str = "sampled"
    T: float = 1e-3
    dt: float = 1e-3
    horizon: float = 2.0
    reference: str = "step"
    step: tuple[float, ...] | None = None
    move_time: float = 1.0
    circle_radius: float = 0.02
    circle_period: float = 2.0
    circle_axes: tuple[str, str] | None = None
    disturbance: str = "none"
    disturbance_amplitude: float = 5.0
    disturbance_time: float = 0.5
    disturbance_frequency: float = 2.7
    impulse_width: float = 0.01
    disturbance_file: str | None = None
    anchor_sines: tuple[tuple[str, float, float, float], ...] = ()
    sea_spectrum: str = "jonswap"
    sea_Hs: float = 0.5
    sea_Tp: float = 6.0
    sea_seed: int = 0
    sea_heading: float = 0.0
    excitation_feedforward: bool = False
    initial_base_offset: float | tuple[float, ...] = 0.0
    initial_base_velocity: float | tuple[float, ...] = 0.0
    initial_joints: Mapping[str, float] = field(default_factory=dict)
    pseudo_inverse: str = "pinv"
    dls_damping: float = 0.01
    dls_threshold: float = 0.02
    cancel_spring: bool = True
    cancel_damper: bool = True
    null_space_gain: float = 0.0
    passive_base: bool = False
    base_damping_gain: float = 0.0
    zn_ku: float = 3.43
    zn_tu: float = 2.88
    zn_N: float = 10.0
    model_error: Mapping[str, float] = field(default_factory=dict)
    estimate: str = "model"
    quantization: float = 0.0
    noise_std: float = 0.0
    noise_seed: int = 0
    torque_limit: float | tuple[float, ...] | str = math.inf
    delay: bool = False
    base_bound: float | tuple[float, ...] = 0.25
    kernel: str = "auto"

    def __post_init__(self):
        # Frozen in fact, not only by name: the mappings and the step cannot be edited later.
        for name in ("initial_joints", "model_error"):
            value = getattr(self, name)
            if not isinstance(value, Mapping):
                raise InvalidType(f"experiment field {name} must be a mapping of names to numbers (got {value!r})")
            object.__setattr__(self, name, FrozenDict(
                {checks.string(k, f"a name in {name}"): checks.number(x, f"{name}[{k!r}]") for k, x in value.items()}))
        # numpy's scalars (np.float32(1e-3), np.int64(0)) are the numbers they hold.
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, np.generic) and not isinstance(value, np.str_):
                object.__setattr__(self, f.name, value.item())
        if self.step is not None:
            step = np.atleast_1d(np.asarray(self.step, dtype=object)) if not isinstance(self.step, str) else None
            if step is None or step.ndim != 1 or step.size == 0:
                raise InvalidType(f"experiment field step must be numbers, one per task axis (got {self.step!r})")
            object.__setattr__(self, "step", tuple(checks.number(x, "experiment field step") for x in step))
        if self.circle_axes is not None:
            axes = tuple(self.circle_axes) if isinstance(self.circle_axes, (list, tuple)) else (self.circle_axes,)
            if len(axes) != 2 or len(set(axes)) != 2 or not all(isinstance(a, str) for a in axes):
                raise InvalidValue(f"circle_axes must name two different task axes (got {self.circle_axes!r})")
            object.__setattr__(self, "circle_axes", axes)
        for name in PER_BASE_JOINT:  # one number, or one per base joint
            value = getattr(self, name)
            if isinstance(value, np.ndarray) and value.ndim == 0:
                object.__setattr__(self, name, value.item())
            elif isinstance(value, (list, tuple, np.ndarray)):
                if len(value) == 0:
                    raise InvalidValue(f"experiment field {name} needs one number or one per base joint (got none)")
                object.__setattr__(self, name, tuple(checks.number(x, f"experiment field {name}") for x in value))
        if isinstance(self.disturbance_file, Path):
            object.__setattr__(self, "disturbance_file", str(self.disturbance_file))
        if not isinstance(self.anchor_sines, (list, tuple)):
            raise InvalidType(f"anchor_sines must be a list of (joint, amplitude, frequency, phase) (got {self.anchor_sines!r})")
        sines = []
        for entry in self.anchor_sines:
            if not isinstance(entry, (list, tuple)) or len(entry) != 4:
                raise InvalidValue(f"an anchor sine is (joint, amplitude, frequency, phase) (got {entry!r})")
            joint, *numbers = entry
            sines.append((checks.string(joint, "an anchor sine's joint"),
                          *(checks.number(x, f"anchor sine {joint!r}: {what}")
                            for x, what in zip(numbers, ("amplitude", "frequency", "phase")))))
        object.__setattr__(self, "anchor_sines", tuple(sines))
        limit = self.torque_limit
        if isinstance(limit, str):
            if limit != "urdf":
                raise InvalidValue(f"torque_limit must be a number, one per actuator, or 'urdf' (got {limit!r})")
        elif isinstance(limit, (list, tuple, np.ndarray)):
            object.__setattr__(self, "torque_limit", tuple(float(x) for x in limit) if all(
                isinstance(x, (int, float)) and not isinstance(x, bool) for x in limit) else tuple(limit))
        self.validate()

    def resolve(self, task_axes, effort=None) -> "Experiment":
        """This experiment with its model-dependent defaults filled in.

        The step defaults to :data:`DEFAULT_STEP` of each of ``task_axes`` and the circle's
        plane to the first two; ``torque_limit = "urdf"`` becomes ``effort`` (the URDF effort
        limit per actuator, model order; <= 0 or missing: none). Given values are checked
        against the model (a per-actuator limit needs one value per coordinate of ``effort``).
        With ``effort`` given (one entry per coordinate), ``kernel = "auto"`` becomes
        :func:`auto_kernel` of its length.
        """
        task_axes = tuple(task_axes)
        limit = self.torque_limit
        if isinstance(limit, str):
            if effort is None:
                raise InvalidValue("torque_limit = 'urdf' needs the model's effort limits")
            limit = tuple(float(e) if e is not None and e > 0 and math.isfinite(e) else math.inf for e in effort)
        elif isinstance(limit, tuple) and effort is not None and len(limit) != len(effort):
            raise InvalidValue(f"torque_limit needs one value for all actuators or {len(effort)} (one per actuator in "
                              f"model order), got {len(limit)}")
        step = self.step if self.step is not None else tuple(DEFAULT_STEP[a] for a in task_axes)
        if len(step) != len(task_axes):
            raise InvalidValue(f"step needs {len(task_axes)} values (one per task axis {', '.join(task_axes)})")
        circle = self.circle_axes
        if self.reference == "circle":
            positions = tuple(a for a in task_axes if a not in ROTATION_AXES)
            if circle is None:
                if len(positions) < 2:
                    raise InvalidValue(f"the circle reference needs two position task axes (the task has "
                                       f"{', '.join(task_axes)})")
                circle = positions[:2]
            for axis in circle:
                if axis in ROTATION_AXES:
                    raise InvalidValue(f"circle_axes names the rotational axis {axis!r}: a circle is drawn by "
                                       "the tip's position (choose two of x, y, z)")
                if axis not in task_axes:
                    raise InvalidValue(f"circle_axes names {axis!r}, which is not a task axis ({', '.join(task_axes)})")
        kernel = auto_kernel(len(effort)) if self.kernel == "auto" and effort is not None else self.kernel
        if step == self.step and circle == self.circle_axes and limit == self.torque_limit and kernel == self.kernel:
            return self
        return replace(self, step=step, circle_axes=circle, torque_limit=limit, kernel=kernel)

    def structural_key(self) -> dict:
        """The fields that shape the generated closed-loop code; the rest are run-time inputs.

        Two experiments with equal keys share one compiled kernel. The key is recorded in the
        kernel's manifest and its hash, and a kernel refuses to run an experiment of another
        key.
        """
        return {
            "controller": self.controller,
            "mode": self.mode,
            "reference": self.reference,
            # The plane of a circle picks the code's rows (None where there is no circle).
            "circle_axes": list(self.circle_axes) if self.reference == "circle" and self.circle_axes else None,
            # The streamed kinds share one kernel: it reads whatever the stream holds.
            "disturbance": "streamed" if self.disturbance in STREAMED_DISTURBANCES else self.disturbance,
            "pseudo_inverse": self.pseudo_inverse,
            "cancel_spring": self.cancel_spring,
            "cancel_damper": self.cancel_damper,
            "estimate": self.estimate,
            "delay": self.delay,
            # Without noise or quantisation the controller sees q itself, and its sines and
            # cosines are shared with the plant's first RK4 stage.
            "noise": self.noise_std > 0,
            "quantized": self.quantization > 0,
            # Null-space damping and torque limits cost ~15 % of a continuous-mode step: a kernel
            # without them is built when they are off (their values stay run-time inputs).
            "null_space": self.null_space_gain > 0,
            "passive_base": self.passive_base,
            "base_damping": self.base_damping_gain > 0,
            "excitation_feedforward": self.excitation_feedforward,
            # (An unresolved "urdf" is taken as limited; resolved, it is the effort limits.)
            "saturated": self.torque_limit == "urdf" or bool(np.isfinite(np.asarray(self.torque_limit, dtype=float)).any()),
            # Resolved against the model (Experiment.resolve), "auto" names the kernel it picks.
            "kernel": self.kernel,
        }

    def check_base(self, base_joints) -> None:
        """Refuse per-base-joint fields of another length than the model's base (one line)."""
        names = tuple(base_joints)
        for name in PER_BASE_JOINT:
            value = getattr(self, name)
            if isinstance(value, tuple) and len(value) != len(names):
                raise InvalidValue(f"{name} needs one value or {len(names)} (one per base joint: {', '.join(names)}), "
                                   f"got {len(value)}")

    @property
    def substeps(self) -> int:
        """RK4 steps per sampling period."""
        return int(round(self.T / self.dt))

    @property
    def n_samples(self) -> int:
        """N, the number of samples after t = 0 (Eq. 24)."""
        return int(round(self.horizon / self.T))

    def validate(self) -> None:
        """Raise OscarmError with a one-line message for any inconsistent field."""
        choice = {"controller": CONTROLLERS, "mode": MODES, "reference": REFERENCES,
                  "disturbance": DISTURBANCES, "pseudo_inverse": PSEUDO_INVERSES, "sea_spectrum": SEA_SPECTRA,
                  "kernel": KERNELS,
                  "estimate": ("model", "paper-printed", "paper-corrected")}
        if isinstance(self.disturbance, str) and ":" in self.disturbance:
            raise InvalidValue(f"disturbance {self.disturbance!r} is a specification (the CLI's and experiment files'): "
                               "from Python it is Experiment(**oscarm.experiment.disturbance_fields("
                               f"{self.disturbance!r}))")
        for name, options in choice.items():
            checks.choice(getattr(self, name), options, name.replace("_", " "))
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name in choice or f.name in ("cancel_spring", "cancel_damper", "delay", "passive_base",
                                              "circle_axes", "disturbance_file", "anchor_sines",
                                              "excitation_feedforward") or (
                    value is None and f.name == "step"):
                continue
            if f.name == "torque_limit" and value == "urdf":
                continue
            if f.name in ("initial_joints", "model_error"):
                values = list(value.values())
            elif f.name in ("step", "torque_limit", *PER_BASE_JOINT) and isinstance(value, tuple):
                values = list(value)
            else:
                values = [value]
            for x in values:
                # An infinite torque limit means none; every other field must be finite.
                checks.number(x, f"experiment field {f.name}", finite=f.name != "torque_limit")
        for name in ("cancel_spring", "cancel_damper", "delay", "passive_base", "excitation_feedforward"):
            checks.boolean(getattr(self, name), f"experiment field {name}")
        checks.integer(self.noise_seed, "noise_seed", minimum=0)
        checks.integer(self.sea_seed, "sea_seed", minimum=0)
        if self.disturbance in ("force", "anchor"):
            if not isinstance(self.disturbance_file, str) or not self.disturbance_file:
                raise InvalidValue(f"disturbance {self.disturbance!r} reads a CSV: give disturbance_file "
                                   f"(--disturbance {self.disturbance}:PATH)")
        elif self.disturbance_file is not None:
            raise InvalidValue(f"disturbance_file is read by the force and anchor disturbances, not {self.disturbance!r}")
        if self.disturbance == "anchor-sines" and not self.anchor_sines:
            raise InvalidValue("disturbance 'anchor-sines' needs anchor_sines: (joint, amplitude, frequency, phase), ...")
        if self.anchor_sines and self.disturbance != "anchor-sines":
            raise InvalidValue(f"anchor_sines move the anchors with disturbance 'anchor-sines', not {self.disturbance!r}")
        if self.excitation_feedforward and self.disturbance not in STREAMED_DISTURBANCES:
            raise InvalidValue(f"excitation_feedforward tells the controller a streamed excitation "
                               f"({', '.join(STREAMED_DISTURBANCES)}); the disturbance is {self.disturbance!r}")
        for name in ("sea_Hs", "sea_Tp"):
            if not getattr(self, name) > 0:
                raise InvalidValue(f"{name} must be > 0 (got {getattr(self, name):g})")
        for joint, _, frequency, _ in self.anchor_sines:
            if not frequency >= 0:
                raise InvalidValue(f"anchor sine {joint!r}: frequency must be >= 0 Hz (got {frequency:g})")
        if not self.horizon > 0:
            raise InvalidValue(f"horizon must be > 0 s (got {self.horizon:g})")
        if not self.T > 0 or not self.dt > 0:
            raise InvalidValue(f"T and dt must be > 0 s (got T={self.T:g}, dt={self.dt:g})")
        if self.dt > self.T * (1 + 1e-12):
            raise InvalidValue(f"dt ({self.dt:g} s) must not exceed the sampling period T ({self.T:g} s)")
        # Bounded up front: a run of more samples or sub-steps than this is a typo, not a plan.
        # (More than MAX_SUBSTEPS sub-steps per sample is refused by the run, unless allowed.)
        if self.horizon / self.T > MAX_SAMPLES or self.T / self.dt > MAX_SAMPLES:
            raise InvalidValue(f"horizon / T and T / dt give {self.horizon / self.T:.3g} samples of {self.T / self.dt:.3g} "
                               f"RK4 steps (at most {MAX_SAMPLES:.0e} of each)")
        if abs(self.substeps * self.dt - self.T) > 1e-9 * self.T:
            raise InvalidValue(f"T ({self.T:g} s) must be an integer multiple of dt ({self.dt:g} s)")
        if abs(self.n_samples * self.T - self.horizon) > 1e-9 * self.horizon:
            raise InvalidValue(f"horizon ({self.horizon:g} s) must be an integer multiple of T ({self.T:g} s)")
        for name in ("move_time", "circle_period", "impulse_width", "zn_ku", "zn_tu", "zn_N"):
            if not getattr(self, name) > 0:
                raise InvalidValue(f"{name} must be > 0 (got {getattr(self, name):g})")
        if not all(b > 0 for b in np.atleast_1d(self.base_bound)):
            raise InvalidValue(f"base_bound must be > 0 (got {self.base_bound!r})")
        for name in ("dls_damping", "dls_threshold", "null_space_gain", "base_damping_gain", "quantization", "noise_std",
                     "circle_radius"):
            if not getattr(self, name) >= 0:
                raise InvalidValue(f"{name} must be >= 0 (got {getattr(self, name):g})")
        if self.torque_limit != "urdf" and not all(x > 0 for x in np.atleast_1d(self.torque_limit)):
            raise InvalidValue(f"torque_limit must be > 0 (got {self.torque_limit!r})")
        for name, factor in self.model_error.items():
            if not (isinstance(factor, (int, float)) and factor > 0 and math.isfinite(factor)):
                raise InvalidValue(f"model error factor for {name!r} must be a positive number (got {factor!r})")
        if self.mode == "continuous" and (self.quantization or self.noise_std or self.delay):
            raise InvalidValue("quantization, noise and delay need mode = 'sampled'")
        if self.estimate != "model" and self.model_error:
            raise InvalidValue("model_error and a paper estimate are alternatives; give one")

    @property
    def label(self) -> str:
        """CCTC (Eq. 19), ACCTC (Eq. 20: the controller's model differs) or ZN (Eq. 31)."""
        if self.controller == "zn":
            return "ZN"
        return "ACCTC" if (self.estimate != "model" or any(f != 1.0 for f in self.model_error.values())) else "CCTC"

    @property
    def realism(self) -> bool:
        """Whether any measurement realism (quantisation, noise, delay, limits) is on."""
        limited = self.torque_limit == "urdf" or bool(np.isfinite(np.asarray(self.torque_limit, dtype=float)).any())
        return bool(self.quantization or self.noise_std or self.delay or limited)


@dataclass(frozen=True)
class Gains:
    """Outer-loop gains for a batch of designs, one row per design, one column per task axis.

    Attributes
    ----------
    Kp, Kd, Ki : ndarray, shape (n_designs, m)
        Proportional (1/s^2), derivative (1/s) and integral (1/s^3) gains of Eq. 18
        (read-only arrays).
    """

    Kp: np.ndarray
    Kd: np.ndarray
    Ki: np.ndarray

    def __post_init__(self):
        arrays = [_gain_array(getattr(self, name), name) for name in ("Kp", "Kd", "Ki")]
        for a in arrays:
            if a.ndim != 2 or a.shape != arrays[0].shape or a.shape[0] == 0 or a.shape[1] == 0:
                raise InvalidValue("Gains needs Kp, Kd and Ki of one shape (n_designs, m), both at least 1, got "
                                   f"{', '.join(str(x.shape) for x in arrays)}; use Gains.of to broadcast")
        for name, a in zip(("Kp", "Kd", "Ki"), arrays):
            object.__setattr__(self, name, freeze_array(a))

    @classmethod
    def default(cls, m: int, n: int = 1) -> "Gains":
        """:data:`DEFAULT_GAINS` on every one of ``m`` axes, for ``n`` designs."""
        return cls.of(*(np.full((n, m), DEFAULT_GAINS[g]) for g in ("Kp", "Kd", "Ki")), m=m)

    @property
    def m(self) -> int:
        """Number of task axes."""
        return self.Kp.shape[1]

    @classmethod
    def of(cls, Kp, Kd, Ki, m: int = 2) -> "Gains":
        """Broadcast scalars, per-axis vectors or (n, m) arrays to a batch of designs.

        Parameters
        ----------
        Kp, Kd, Ki : float or array_like
            Each a scalar (every design and axis), a vector of length m (one design's gains per
            axis), or an array of shape (n, 1) (one gain per design, on every axis) or (n, m).
            Units 1/s^2, 1/s, 1/s^3. A vector of another length is refused rather than read as
            n designs, which would mean something else when n = m.
        m : int, default 2
            Number of task axes.

        Returns
        -------
        Gains
            n designs, n the largest row count given (the others broadcast from 1).
        """
        m = checks.integer(m, "m (the number of task axes)", minimum=1)
        arrays = []
        for name, x in zip(("Kp", "Kd", "Ki"), (Kp, Kd, Ki)):
            a = _gain_array(x, name)
            if a.ndim == 0:
                a = a.reshape(1, 1)
            elif a.ndim == 1:
                # Only one reading of a vector: one design's gains per axis. A length-based
                # guess (n designs when the length is not m) would flip meaning at n = m.
                if a.size != m:
                    raise InvalidValue(f"{name} has {a.size} values for {m} task axes: a vector is one design's gains "
                                       f"per axis (length {m}); pass n designs as an (n, 1) column or an (n, {m}) array")
                a = a.reshape(1, m)
            if a.ndim != 2 or a.shape[0] == 0 or a.shape[1] not in (1, m):
                raise InvalidValue(f"{name} must be a scalar, a vector of {m} (one per task axis) or an array of shape "
                                   f"(n, 1) or (n, {m}); got shape {a.shape}")
            arrays.append(a)
        rows = {a.shape[0] for a in arrays} - {1}
        if len(rows) > 1:
            raise InvalidValue(f"Kp, Kd and Ki give different numbers of designs ({', '.join(map(str, sorted(rows)))})")
        n = rows.pop() if rows else 1
        arrays = [np.ascontiguousarray(np.broadcast_to(a, (n, m))) for a in arrays]
        return cls(*arrays)

    @property
    def n(self) -> int:
        """Number of designs."""
        return self.Kp.shape[0]

    def routh_stable(self) -> np.ndarray:
        """:func:`routh_stable` (Eq. 22) per design and axis, shape (n, m)."""
        return routh_stable(self.Kp, self.Kd, self.Ki)

    def check(self, allow_unstable: bool = False, axes: Sequence[str] | None = None) -> None:
        """Refuse non-positive gains, and gains that violate Eq. 22 unless allowed; ``axes``
        names the task axes in the message (else their index)."""
        for name, a in (("Kp", self.Kp), ("Kd", self.Kd), ("Ki", self.Ki)):
            if not np.all(np.isfinite(a)):
                raise InvalidValue(f"{name} must be finite on every axis (got {a[~np.isfinite(a)][0]:g})")
        for name, a in (("Kp", self.Kp), ("Kd", self.Kd)):
            if np.any(a <= 0):
                raise InvalidValue(f"{name} must be > 0 on every axis (got {a[~(a > 0)][0]:g})")
        if np.any(self.Ki < 0):
            raise InvalidValue(f"Ki must be >= 0 on every axis (got {self.Ki[self.Ki < 0][0]:g})")
        if not allow_unstable and not np.all(self.routh_stable()):
            i, a = np.argwhere(~self.routh_stable())[0]
            axis = axes[a] if axes is not None else a
            raise InvalidValue(
                f"design {i} axis {axis}: Ki = {self.Ki[i, a]:g} >= Kd Kp = {self.Kd[i, a] * self.Kp[i, a]:g} "
                "violates the Routh condition (Eq. 22): raise Kd or Kp, or lower Ki (simulate runs it with "
                "--allow-unstable, the API with allow_unstable=True)"
            )

    def as_array(self) -> np.ndarray:
        """Shape (n, 3 m): [Kp per axis, Kd per axis, Ki per axis] per design."""
        return np.ascontiguousarray(np.hstack([self.Kp, self.Kd, self.Ki]))


def _gain_array(x, name: str) -> np.ndarray:
    """Gains as a float array: numbers only (no strings, no booleans) and finite."""
    a = np.array(x, copy=True)
    if a.dtype.kind not in "iuf":
        raise InvalidType(f"{name} must be numbers (got {x!r})")
    a = a.astype(float)
    if not np.all(np.isfinite(a)):
        raise InvalidValue(f"{name} must be finite (got {a[~np.isfinite(a)][0]:g})")
    return a


def ziegler_nichols(ku: float, tu: float) -> dict[str, float]:
    """Eq. 31's settings (:func:`zn_settings`) and their parallel-form equivalents.

    Returns kc, Ti, Td and Kp = kc, Ki = kc / Ti, Kd = kc Td.
    """
    kc, Ti, Td = zn_settings(ku, tu)
    return {"kc": kc, "Ti": Ti, "Td": Td, "Kp": kc, "Ki": kc / Ti, "Kd": kc * Td}


def disturbance_fields(spec: str) -> dict:
    """The experiment fields of a ``--disturbance`` specification.

    ``none``, ``impulse``, ``sine``; ``force:PATH`` and ``anchor:PATH`` (a CSV);
    ``anchor-sines:JOINT:AMP:FREQ:PHASE[;JOINT:AMP:FREQ:PHASE...]`` (m or rad, Hz, rad);
    ``sea:SPECTRUM:HS:TP:SEED[:HEADING]`` (jonswap or pm, m, s, an integer, rad). The fields of
    the other kinds are reset, so a flag replaces a config file's excitation whole.
    """
    defaults = {f.name: f.default for f in fields(Experiment)}
    reset = {name: defaults[name] for name in ("disturbance_file", "anchor_sines", "sea_spectrum", "sea_Hs",
                                               "sea_Tp", "sea_seed", "sea_heading")}
    return {**reset, **_given_by_spec(spec)}


def _given_by_spec(spec: str) -> dict:
    """The fields a ``--disturbance`` specification gives a value, ``disturbance`` among them."""
    spec = checks.string(spec, "--disturbance").strip()
    kind, colon, rest = spec.partition(":")
    usage = ("--disturbance expects none, impulse, sine, force:PATH, anchor:PATH, "
             "anchor-sines:JOINT:AMP:FREQ:PHASE[;...] or sea:SPECTRUM:HS:TP:SEED[:HEADING]")
    if kind not in DISTURBANCES:
        raise InvalidValue(f"unknown disturbance {kind!r}; {usage}")
    if kind in ("none", "impulse", "sine"):
        if colon:
            raise InvalidValue(f"{usage} (got {spec!r}: {kind} takes no ':' part)")
        return {"disturbance": kind}
    if kind in ("force", "anchor"):
        if not rest:
            raise InvalidValue(f"{usage} (got {spec!r}: the CSV's path is missing)")
        return {"disturbance": kind, "disturbance_file": rest}
    try:
        if kind == "anchor-sines":
            sines = []
            for item in rest.split(";"):
                joint, amplitude, frequency, phase = item.split(":")
                sines.append((joint.strip(), float(amplitude), float(frequency), float(phase)))
            return {"disturbance": kind, "anchor_sines": tuple(sines)}
        if kind == "sea":
            parts = rest.split(":")
            if len(parts) not in (4, 5):
                raise ValueError
            spectrum, hs, tp, seed, *heading = parts
            return {"disturbance": kind, "sea_spectrum": spectrum.strip(), "sea_Hs": float(hs), "sea_Tp": float(tp),
                    "sea_seed": int(seed), **({"sea_heading": float(heading[0])} if heading else {})}
    except ValueError:
        raise InvalidValue(f"{usage} (got {spec!r})") from None
    raise InvalidValue(f"{usage} (got {spec!r})")


_TUPLE_FIELDS = {"step"}
_MAPPING_FIELDS = {"initial_joints", "model_error"}


def check_experiment(value) -> "Experiment":
    """``value`` if it is an :class:`Experiment`, else one line saying how to make one."""
    if not isinstance(value, Experiment):
        raise InvalidType(f"experiment is an Experiment (got {type(value).__name__}): Experiment(**fields), or "
                          "oscarm.experiment.experiment_from_mapping for a mapping")
    return value


def _expanded_disturbance(data: Mapping, where: str) -> dict:
    """``data`` with a ``disturbance`` given as the CLI's specification (``sea:jonswap:0.1:4:7``,
    ``force:PATH``, ...) replaced by the fields it stands for; a field given beside it as well
    is refused (two values of one thing)."""
    data = dict(data)
    spec = data.get("disturbance")
    if not (isinstance(spec, str) and ":" in spec):
        return data
    try:
        given = _given_by_spec(spec)
    except OscarmError as exc:
        raise InvalidValue(f"{where}: {str(exc).replace('--disturbance', 'disturbance')}") from None
    both = [key for key in given if key != "disturbance" and key in data]
    if both:
        raise InvalidValue(f"{where}: disturbance = {spec!r} sets {both[0]} already; give it once")
    return {**data, **given}


def experiment_from_mapping(data: Mapping, where: str = "experiment") -> Experiment:
    """Build an Experiment from a mapping (a TOML table); unknown keys are errors. A
    ``disturbance`` may be the CLI's specification (:func:`disturbance_fields`). A record's
    ``"inf"`` and ``"-inf"`` (JSON has no infinity: :func:`oscarm.records.config_value`) are
    read back as the numbers, so a recorded experiment (a study's, a tuning run's) builds again."""
    known = tuple(f.name for f in fields(Experiment))
    checks.refuse_unknown(data, known, "experiment field", where)
    data = _expanded_disturbance(data, where)
    kwargs = {}
    numeric = {f.name for f in fields(Experiment) if isinstance(f.default, float)} | _TUPLE_FIELDS
    for key, value in data.items():
        if key in numeric and isinstance(value, str) and value in ("inf", "-inf"):
            value = float(value)
        elif key in numeric and isinstance(value, list) and any(isinstance(v, str) and v in ("inf", "-inf") for v in value):
            value = [float(v) if isinstance(v, str) and v in ("inf", "-inf") else v for v in value]
        if key in _TUPLE_FIELDS and value is not None and not isinstance(value, (list, tuple)):
            value = [value]  # one number for a one-axis task
        if key in _TUPLE_FIELDS | {"circle_axes", "torque_limit"} and isinstance(value, list):
            value = tuple(value)
        if key in _MAPPING_FIELDS and not isinstance(value, Mapping):
            raise InvalidType(f"{where}: {key} must be a table of names and numbers (got {value!r})")
        kwargs[key] = value
    try:
        return Experiment(**kwargs)
    except InvalidType as exc:
        raise InvalidType(f"{where}: {exc}") from None
    except OscarmError as exc:
        raise InvalidValue(f"{where}: {exc}") from None


def load_experiment(path: str | Path) -> tuple[Experiment, dict]:
    """Read a TOML experiment file: ``[experiment]`` fields and an optional ``[gains]`` table.

    Returns
    -------
    (Experiment, dict)
        The experiment and the raw ``[gains]`` table (``Kp``, ``Kd``, ``Ki``: per-axis lists).
    """
    path = Path(path)
    data = checks.parse_toml(checks.read_text(path, "experiment file"), str(path))
    checks.refuse_unknown(data, ("experiment", "gains"), "table", str(path))
    for table in ("experiment", "gains"):
        if not isinstance(data.get(table, {}), Mapping):
            raise InvalidType(f"{path}: [{table}] must be a table")
    gains = data.get("gains", {})
    checks.refuse_unknown(gains, ("Kp", "Kd", "Ki"), "gain in [gains]", str(path))
    for key, value in gains.items():
        values = value if isinstance(value, list) else [value]
        if not values:
            raise InvalidValue(f"{path}: gains.{key} is an empty list")
        for x in values:
            checks.number(x, f"{path}: gains.{key}")
    table = _expanded_disturbance(data.get("experiment", {}), str(path))
    file = table.get("disturbance_file")
    if isinstance(file, str) and file and not Path(file).is_absolute():
        table["disturbance_file"] = str(path.parent / file)  # next to the experiment file, as the xacro is
    return experiment_from_mapping(table, str(path)), gains


def parse_model_error(spec: str, names, kinds: Mapping[str, str]) -> dict[str, float]:
    """Parse a model-error SPEC into factors by parameter name (ACCTC, Eq. 20).

    Two forms:

    - ``NAME=FACTOR[,NAME=FACTOR...]``, e.g. ``m2=1.2,Kb=0.9``: the controller's model uses
      each named parameter times its factor;
    - ``uniform:SPREAD[:SEED]`` or ``normal:SIGMA[:SEED]``: every mass, length and stiffness
      gets a factor drawn from U(1 - SPREAD, 1 + SPREAD) or N(1, SIGMA) (clipped to >= 0.05)
      with the given seed (default 0).
    """
    spec = spec.strip()
    if not spec:
        return {}
    head = spec.split(":")[0]
    if head in ("uniform", "normal"):
        parts = spec.split(":")
        try:
            if len(parts) > 3:
                raise ValueError
            width = float(parts[1])
            seed = int(parts[2]) if len(parts) > 2 else 0
            if seed < 0:
                raise ValueError
        except (IndexError, ValueError):
            raise InvalidValue(f"model error {spec!r}: expected {head}:WIDTH[:SEED] (SEED an integer >= 0)") from None
        if not (width >= 0 and math.isfinite(width)):
            raise InvalidValue(f"model error {spec!r}: the width must be a finite number >= 0")
        rng = np.random.default_rng(seed)
        chosen = [n for n in names if kinds[n] in ("mass", "length", "stiffness")]
        draws = rng.uniform(1 - width, 1 + width, len(chosen)) if head == "uniform" else rng.normal(1, width, len(chosen))
        return {n: float(max(f, 0.05)) for n, f in zip(chosen, draws)}
    factors = {}
    for item in spec.split(","):
        name, sep, value = item.partition("=")
        name = name.strip()
        if not sep:
            raise InvalidValue(f"model error {item!r}: expected NAME=FACTOR, uniform:SPREAD[:SEED] or normal:SIGMA[:SEED]")
        if name not in names:
            raise InvalidValue(f"model error names {name!r}, which is not a parameter ({', '.join(names)})")
        if name in factors:
            raise InvalidValue(f"model error names {name!r} twice: give each parameter's factor once")
        try:
            factor = float(value)
        except ValueError:
            raise InvalidValue(f"model error factor for {name!r} is not a number ({value!r})") from None
        if not (factor > 0 and math.isfinite(factor)):
            raise InvalidValue(f"model error factor for {name!r} must be a positive number (got {value})")
        factors[name] = factor
    return factors
