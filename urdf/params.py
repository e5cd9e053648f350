"""Parameter files: the single source of truth for a model's numbers.

A parameter file (TOML) names the xacro it parameterises, the base joint (``[model] base_joint``)
or the base's joints (a ``[base]`` table: ``joints``, ``actuated``, ``excited``), the tip frame, the
task axes, which parameter is the stiffness or damping of which joint, the gravity parameter and
direction, and every parameter with its value, unit, kind, source and note. See
``urdf/params/default.toml`` for the built-in model.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Mapping

import numpy as np

import oscarm.checks as checks
from oscarm.coordinates import TASK_AXES
from oscarm.errors import InvalidType, InvalidValue, warn

PACKAGE_DIR = Path(__file__).resolve().parent
DEFAULT_PARAMS = PACKAGE_DIR / "params" / "default.toml"
#: The extended study's model: a Panda (example-robot-data) on a passive heave-pitch-roll deck.
SHIP_DECK_PARAMS = PACKAGE_DIR / "params" / "panda_on_deck.toml"

#: Allowed range per parameter kind (the one table, in the neutral :mod:`oscarm.checks`).
KIND_RANGES = checks.KIND_RANGES
AXES = TASK_AXES


@dataclass(frozen=True)
class Parameter:
    """One physical parameter.

    Attributes
    ----------
    name : str
        Symbol, as used in the xacro (``$(arg name)``) and on the command line.
    value : float
        Value in SI units (see ``unit``).
    unit : str
        SI unit, e.g. ``"kg"``, ``"m"``, ``"N/m"``.
    kind : str
        One of :data:`KIND_RANGES`; decides the allowed range.
    source : str
        ``"paper"`` if the paper states the value, ``"assumption"`` if we chose it.
    note : str
        Free text: what the parameter is and why it has this value.
    """

    name: str
    value: float
    unit: str
    kind: str
    source: str
    note: str = ""


#: The keys of a parameter file's ``[model]`` table.
MODEL_KEYS = ("name", "xacro", "base_joint", "tip_frame", "task_axes", "gravity", "urdf_friction", "urdf_inertia")
#: The keys of a parameter file's ``[base]`` table.
BASE_KEYS = ("joints", "actuated", "excited")


@dataclass(frozen=True)
class ParameterSet:
    """A parsed, validated parameter file (see the module docstring).

    Attributes
    ----------
    path : Path
        The file it was read from.
    name : str
        Model name, used in the generated folder's name.
    xacro : Path
        The parameterised xacro (absolute).
    base_joints : tuple of str
        The oscillatory base's joints, each prismatic or revolute, the first moving joints of the
        chain from the root to the arm (``[base] joints``, or ``[model] base_joint`` for one).
    base_actuated : tuple of bool
        Whether each base joint has an actuator (``[base] actuated``; default all, as in the
        paper's force-generated base).
    base_excited : str
        The base joint on which impulse and sine excitations act (``[base] excited``; default
        the first).
    tip_frame : str
        Name of the end-effector frame.
    task_axes : tuple of str
        Axes of the task coordinates H, in order: the tip's position along the world axes
        (``"x"``, ``"y"``, ``"z"``, m) and its orientation about them (``"rx"``, ``"ry"``,
        ``"rz"``, rad, measured from the start orientation; :mod:`oscarm.coordinates`).
    gravity_parameter : str
        Name of the parameter holding the magnitude of gravity, in m/s^2.
    gravity_direction : tuple of float
        Unit vector of gravity in the world frame.
    springs, dampers : dict of str to str
        Joint name to the name of its stiffness (K) or damping (D) parameter.
    rao : dict of str to dict
        ``[rao.<base joint>]``: the response amplitude operator of that joint's anchor to a sea
        (:mod:`oscarm.runtime.excitation`): ``omega`` (rad/s, strictly increasing), ``gain``
        (m/m on a heave joint, rad/rad of the wave slope on a tilting one) and ``phase`` (rad,
        default 0; the anchor follows g a cos(omega t + phi + phase), so a negative phase lags),
        interpolated linearly in omega. A base joint without one follows the water
        (gain 1, phase 0).
    parameters : dict of str to Parameter
        Every parameter, in file order.
    initial : dict of str to float
        The ``[initial]`` table: start angles (rad) or positions (m) of arm joints by name, used
        where an experiment names none (see :meth:`oscarm.runtime.ClosedLoop.start_pose`).
    locked : dict of str to float
        The ``[locked]`` table: joints held at these values (rad or m), each read as a fixed
        joint there, so the model has no coordinate for it: a tree robot's other arm, a mobile
        base's wheels, a head, a gripper (a mimic joint following a locked one is locked with it).
    urdf_inertia : str
        ``[model] urdf_inertia``: ``"refuse"`` (the default: a moving link whose inertia matrix is
        not positive semi-definite is an error) or ``"repair"`` (each such matrix replaced by the
        nearest positive semi-definite one, its negative eigenvalues set to 0, with a warning
        naming the links, for URDFs one cannot edit).
    urdf_friction : str
        ``[model] urdf_friction``: ``"refuse"`` (the default: a joint with URDF ``friction`` > 0
        is an error, since oscarm models viscous damping only) or ``"ignore"`` (leave the URDF's
        Coulomb friction out of the model, for URDFs one cannot edit).
    """

    path: Path
    name: str
    xacro: Path
    base_joints: tuple[str, ...]
    tip_frame: str
    task_axes: tuple[str, ...]
    gravity_parameter: str
    gravity_direction: tuple[float, float, float]
    springs: dict[str, str] = field(default_factory=dict)
    dampers: dict[str, str] = field(default_factory=dict)
    parameters: dict[str, Parameter] = field(default_factory=dict)
    initial: dict[str, float] = field(default_factory=dict)
    locked: dict[str, float] = field(default_factory=dict)
    urdf_friction: str = "refuse"
    urdf_inertia: str = "refuse"
    base_actuated: tuple[bool, ...] = ()
    base_excited: str = ""
    rao: dict[str, dict[str, tuple[float, ...]]] = field(default_factory=dict)

    def __post_init__(self):
        joints = tuple(self.base_joints)
        object.__setattr__(self, "base_joints", joints)
        if not joints or len(set(joints)) != len(joints):
            raise InvalidValue(f"{self.path}: the base needs one or more distinct joints (got {list(joints)})")
        actuated = tuple(self.base_actuated) if self.base_actuated else (True,) * len(joints)
        if len(actuated) != len(joints) or not all(isinstance(a, bool) for a in actuated):
            raise InvalidValue(f"{self.path}: [base] actuated needs one boolean per base joint ({len(joints)}: "
                               f"{', '.join(joints)}), got {list(self.base_actuated)}")
        object.__setattr__(self, "base_actuated", actuated)
        excited = self.base_excited or joints[0]
        checks.choice(excited, joints, "[base] excited joint", str(self.path))
        object.__setattr__(self, "base_excited", excited)

    @property
    def base_joint(self) -> str:
        """The base's joint, for a base of one joint (the paper's); see :attr:`base_joints` for any."""
        if len(self.base_joints) != 1:
            raise InvalidValue(f"{self.path}: the base has {len(self.base_joints)} joints ({', '.join(self.base_joints)}); "
                               "this asks for one: use base_joints")
        return self.base_joints[0]

    def with_base_joints(self, joints) -> "ParameterSet":
        """A copy whose base is ``joints``: ``--base-joint A,B``. A joint the file's ``[base]``
        has keeps its ``actuated`` flag, a new one is actuated; the file's excited joint stays
        excited if kept, else the first is. A passive joint of the file's base left out of
        ``joints`` becomes an actuated arm joint, which is said (an ``OscarmWarning``)."""
        joints = tuple(joints)
        held = [j for j in joints if j in self.locked]
        if held:
            raise InvalidValue(f"--base-joint names {held[0]}, which {self.path}'s [locked] holds: a base joint moves")
        actuated = dict(zip(self.base_joints, self.base_actuated))
        dropped = [j for j in self.base_joints if j not in joints and not actuated[j]]
        if dropped:
            warn(f"the base named ({', '.join(joints)}) leaves out {', '.join(dropped)}, passive in {self.path}'s "
                 f"[base]: {'it becomes an actuated arm joint' if len(dropped) == 1 else 'they become actuated arm joints'}"
                 f" (name {'it' if len(dropped) == 1 else 'them'} in the base to keep {'it' if len(dropped) == 1 else 'them'}"
                 " passive)")
        excited = self.base_excited if self.base_excited in joints else joints[0]
        return replace(self, base_joints=joints, base_actuated=tuple(actuated.get(j, True) for j in joints),
                       base_excited=excited)

    @property
    def names(self) -> tuple[str, ...]:
        """Parameter names in file order (the order of the parametric input ``p``)."""
        return tuple(self.parameters)

    def values(self) -> dict[str, float]:
        """Parameter values by name, in file order."""
        return {n: p.value for n, p in self.parameters.items()}

    def vector(self) -> np.ndarray:
        """Parameter values as an array of shape (n_parameters,), in file order."""
        return np.array([p.value for p in self.parameters.values()], dtype=float)

    def with_values(self, overrides: Mapping[str, object]) -> "ParameterSet":
        """Return a copy with some values replaced, validated like the file's own.

        Parameters
        ----------
        overrides : mapping of str to float or str
            New values by parameter name; strings are parsed as numbers.

        Raises
        ------
        OscarmError
            For an unknown name, a non-numeric or NaN value, or a value out of range.
        """
        params = dict(self.parameters)
        for name, raw in overrides.items():
            checks.refuse_unknown([name], tuple(self.parameters), "parameter")
            value = checks.number(raw, f"parameter {name!r}", parse_strings=True)
            checks.in_kind_range(value, params[name].kind, f"parameter {name!r}")
            params[name] = replace(params[name], value=value)
        return replace(self, parameters=params)


def _table(data: dict, key: str, where: str) -> dict:
    value = data.get(key, {})
    if not isinstance(value, dict):
        raise InvalidType(f"{where}: [{key}] must be a table")
    return value


#: The tables of a parameter file, and the fields of one ``[parameters.NAME]`` table.
TABLES = ("model", "base", "springs", "dampers", "parameters", "initial", "locked", "rao")
PARAMETER_FIELDS = ("value", "unit", "kind", "source", "note")


def parse_parameters(text: str, path: Path) -> ParameterSet:
    """Parse and validate the text of a parameter file (see :func:`load_parameters`).

    Every value is typed strictly (:mod:`oscarm.checks`): strings where names belong, numbers
    (an integer is accepted) where values do, a list of strings for ``task_axes``; an unknown
    table or key is refused with the nearest valid name.
    """
    where = str(path)
    data = checks.parse_toml(text, where)

    checks.refuse_unknown(data, TABLES, "table", where)
    model = _table(data, "model", where)
    checks.refuse_unknown(model, MODEL_KEYS, "key in [model]", where)
    for key in ("name", "xacro", "tip_frame"):
        if key not in model:
            raise InvalidValue(f"{where}: [model] needs a string {key!r}")
        checks.string(model[key], f"{where}: [model] {key}")
    base = _table(data, "base", where)
    checks.refuse_unknown(base, BASE_KEYS, "key in [base]", where)
    if ("base_joint" in model) == ("joints" in base):
        raise InvalidValue(f"{where}: name the base with [model] base_joint = \"NAME\" (one joint) or [base] joints = "
                           "[\"A\", \"B\", ...], one of the two")
    if "base_joint" in model:  # the one-joint shorthand; [base] may still say actuated and excited
        base_joints = (checks.string(model["base_joint"], f"{where}: [model] base_joint"),)
    else:
        names = base["joints"]
        if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
            raise InvalidType(f"{where}: [base] joints must be a list of joint names (got {names!r})")
        base_joints = tuple(names)
    actuated = base.get("actuated", [True] * len(base_joints))
    if not isinstance(actuated, list) or not actuated or not all(isinstance(a, bool) for a in actuated):
        raise InvalidType(f"{where}: [base] actuated must be a list of booleans, one per base joint (got {actuated!r})")
    excited = checks.string(base.get("excited", base_joints[0]), f"{where}: [base] excited")
    checks.model_name(model["name"], f"{where}: [model] name")
    friction = checks.choice(model.get("urdf_friction", "refuse"), ("refuse", "ignore"), "[model] urdf_friction", where)
    inertia = checks.choice(model.get("urdf_inertia", "refuse"), ("refuse", "repair"), "[model] urdf_inertia", where)

    parameters: dict[str, Parameter] = {}
    for name, entry in _table(data, "parameters", where).items():
        what = f"{where}: parameter {name!r}"
        if not isinstance(entry, dict):
            raise InvalidType(f"{what} must be a table with value, unit, kind, source")
        # An unknown field first: a misspelt one ("valeu") is why the right one seems missing.
        checks.refuse_unknown(entry, PARAMETER_FIELDS, f"field of parameter {name!r}", where)
        missing = [k for k in PARAMETER_FIELDS[:4] if k not in entry]
        if missing:
            raise InvalidValue(f"{what} lacks {', '.join(missing)}")
        kind = checks.choice(entry["kind"], tuple(KIND_RANGES), "kind", what)
        source = checks.choice(entry["source"], ("paper", "assumption"), "source", what)
        unit = checks.string(entry["unit"], f"{what}: unit")
        note = entry.get("note", "")
        if not isinstance(note, str):
            raise InvalidType(f"{what}: note must be a string (got {note!r})")
        value = checks.number(entry["value"], what)
        checks.in_kind_range(value, kind, what)
        parameters[name] = Parameter(name, value, unit, kind, source, note)
    if not parameters:
        raise InvalidValue(f"{where}: no [parameters]")

    def joint_map(key: str, kind: str) -> dict[str, str]:
        mapping = {}
        for joint, pname in _table(data, key, where).items():
            if not isinstance(pname, str):
                raise InvalidType(f"{where}: [{key}] {joint} must name a parameter (got {pname!r})")
            if pname not in parameters:
                raise InvalidValue(f"{where}: [{key}] {joint} = {pname!r} is not a parameter"
                                   f"{checks.nearest(pname, parameters)}")
            if parameters[pname].kind != kind:
                raise InvalidValue(f"{where}: [{key}] {joint} = {pname!r} is not a {kind}")
            mapping[joint] = pname
        return mapping

    gravity = model.get("gravity", {})
    if not isinstance(gravity, dict) or "parameter" not in gravity or "direction" not in gravity:
        raise InvalidValue(f"{where}: [model] gravity needs parameter and direction")
    checks.refuse_unknown(gravity, ("parameter", "direction"), "key in [model] gravity", where)
    gparam = gravity["parameter"]
    if not isinstance(gparam, str) or gparam not in parameters or parameters[gparam].kind != "gravity":
        raise InvalidValue(f"{where}: gravity parameter {gparam!r} is not a gravity parameter")
    if not isinstance(gravity["direction"], list) or len(gravity["direction"]) != 3:
        raise InvalidValue(f"{where}: gravity direction must be a unit 3-vector (got {gravity['direction']!r})")
    direction = [checks.number(x, f"{where}: gravity direction") for x in gravity["direction"]]
    norm = math.sqrt(sum(x * x for x in direction))
    if abs(norm - 1.0) > 1e-12:
        raise InvalidValue(f"{where}: gravity direction must be a unit 3-vector (got {direction})")

    axes = model.get("task_axes", ["x", "y"])
    if not isinstance(axes, list) or not all(isinstance(a, str) for a in axes):
        raise InvalidType(f"{where}: task_axes must be a list of axis names such as [\"x\", \"y\"] (got {axes!r})")
    axes = tuple(axes)
    if not axes or len(set(axes)) != len(axes) or any(a not in AXES for a in axes):
        twice = sorted({a for a in axes if axes.count(a) > 1})
        why = f"names {', '.join(twice)} twice" if twice else "must be distinct axes"
        raise InvalidValue(f"{where}: task_axes {why} among {', '.join(AXES)} (got {list(axes)})")

    initial = {str(joint): checks.number(value, f"{where}: [initial] {joint}")
               for joint, value in _table(data, "initial", where).items()}
    locked = {str(joint): checks.number(value, f"{where}: [locked] {joint}")
              for joint, value in _table(data, "locked", where).items()}
    for joint in locked:
        if joint in base_joints:
            raise InvalidValue(f"{where}: [locked] names the base joint {joint!r}: the base moves on its springs")
        if joint in initial:
            raise InvalidValue(f"{where}: [locked] and [initial] both name {joint!r}: a locked joint has no start value")
        for table in ("springs", "dampers"):
            if joint in _table(data, table, where):
                raise InvalidValue(f"{where}: [locked] and [{table}] both name {joint!r}: a locked joint does not move")
    rao = _rao_tables(_table(data, "rao", where), base_joints, where)
    xacro = (path.parent / model["xacro"]).resolve()
    return ParameterSet(
        path=path,
        name=model["name"],
        xacro=xacro,
        base_joints=base_joints,
        base_actuated=tuple(actuated),
        base_excited=excited,
        tip_frame=model["tip_frame"],
        task_axes=axes,
        gravity_parameter=gparam,
        gravity_direction=(direction[0], direction[1], direction[2]),
        springs=joint_map("springs", "stiffness"),
        dampers=joint_map("dampers", "damping"),
        parameters=parameters,
        initial=initial,
        locked=locked,
        urdf_friction=friction,
        urdf_inertia=inertia,
        rao=rao,
    )


def _rao_tables(tables: dict, base_joints, where: str) -> dict[str, dict[str, tuple[float, ...]]]:
    """The checked ``[rao.<base joint>]`` tables (see :class:`ParameterSet`)."""
    out = {}
    for joint, table in tables.items():
        if joint not in base_joints:
            raise InvalidValue(f"{where}: [rao.{joint}]: {joint!r} is not a base joint (the base: {', '.join(base_joints)})")
        if not isinstance(table, dict):
            raise InvalidType(f"{where}: [rao.{joint}] must be a table of omega, gain and phase lists")
        checks.refuse_unknown(table, ("omega", "gain", "phase"), "field", f"{where}: [rao.{joint}]")
        lists = {}
        for name in ("omega", "gain", "phase"):
            raw = table.get(name, [0.0] * len(table.get("omega", [])) if name == "phase" else None)
            if not isinstance(raw, list) or not raw:
                raise InvalidType(f"{where}: [rao.{joint}] {name} must be a list of numbers")
            lists[name] = tuple(checks.number(x, f"{where}: [rao.{joint}] {name}") for x in raw)
        n = len(lists["omega"])
        if n < 2 or any(len(v) != n for v in lists.values()):
            raise InvalidValue(f"{where}: [rao.{joint}] needs omega, gain (and phase) of one length, 2 or more "
                               f"(got {', '.join(f'{k} {len(v)}' for k, v in lists.items())})")
        omega = lists["omega"]
        if omega[0] <= 0 or any(b <= a for a, b in zip(omega, omega[1:])):
            raise InvalidValue(f"{where}: [rao.{joint}] omega must be > 0 rad/s and strictly increase (got {list(omega)})")
        if any(g < 0 for g in lists["gain"]):
            raise InvalidValue(f"{where}: [rao.{joint}] gain must be >= 0 (got {list(lists['gain'])})")
        out[joint] = lists
    return out


def load_parameters(
    path: str | Path | None = None, overrides: Mapping[str, object] | None = None
) -> ParameterSet:
    """Read a parameter file and apply overrides.

    Parameters
    ----------
    path : str or Path, optional
        TOML parameter file; defaults to :data:`DEFAULT_PARAMS`.
    overrides : mapping of str to float or str, optional
        Values replacing the file's, e.g. ``{"m1": 0.6}``.

    Returns
    -------
    ParameterSet

    Raises
    ------
    OscarmError
        If the file is missing or invalid, or an override is unknown or out of range.
    """
    if path is not None and not isinstance(path, (str, os.PathLike)):
        raise InvalidType(f"the parameter file must be a path (got {path!r})")
    if overrides is not None and not isinstance(overrides, Mapping):
        raise InvalidType(f"parameter overrides must be a mapping of names to values (got {overrides!r})")
    path = Path(path) if path is not None else DEFAULT_PARAMS
    text = checks.read_text(path, "parameter file")
    pset = parse_parameters(text, path.resolve())
    return pset.with_values(overrides) if overrides else pset


def parse_assignments(items: list[str] | None) -> dict[str, str]:
    """Parse ``NAME=VALUE`` strings (the CLI's ``--set``) into a dict of raw strings."""
    out: dict[str, str] = {}
    for item in items or []:
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise InvalidValue(f"--set expects NAME=VALUE (got {item!r})")
        out[name.strip()] = value
    return out
