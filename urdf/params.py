"""Parameter files: the single source of truth for a model's numbers.

A parameter file (TOML) names the xacro it parameterises, the base joint, the tip frame, the
task axes, which parameter is the stiffness or damping of which joint, the gravity parameter and
direction, and every parameter with its value, unit, kind, source and note. See
``urdf/params/default.toml`` for the built-in model.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Mapping

import numpy as np

from oscarm.errors import OscarmError

PACKAGE_DIR = Path(__file__).resolve().parent
DEFAULT_PARAMS = PACKAGE_DIR / "params" / "default.toml"

#: Allowed range per parameter kind: (lower bound, lower bound is inclusive).
KIND_RANGES: dict[str, tuple[float, bool]] = {
    "mass": (0.0, False),
    "length": (0.0, False),
    "range": (0.0, False),
    "stiffness": (0.0, True),
    "damping": (0.0, True),
    "gravity": (0.0, True),
}
AXES = ("x", "y", "z")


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
MODEL_KEYS = ("name", "xacro", "base_joint", "tip_frame", "task_axes", "gravity", "urdf_friction")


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
    base_joint, tip_frame : str
        Name of the oscillatory base's joint and of the end-effector frame.
    task_axes : tuple of str
        World axes (``"x"``, ``"y"``, ``"z"``) of the task coordinates H, in order.
    gravity_parameter : str
        Name of the parameter holding the magnitude of gravity, in m/s^2.
    gravity_direction : tuple of float
        Unit vector of gravity in the world frame.
    springs, dampers : dict of str to str
        Joint name to the name of its stiffness (K) or damping (D) parameter.
    parameters : dict of str to Parameter
        Every parameter, in file order.
    initial : dict of str to float
        The ``[initial]`` table: start angles (rad) or positions (m) of arm joints by name, used
        where an experiment names none (see :meth:`oscarm.runtime.ClosedLoop.start_pose`).
    urdf_friction : str
        ``[model] urdf_friction``: ``"refuse"`` (the default: a joint with URDF ``friction`` > 0
        is an error, since oscarm models viscous damping only) or ``"ignore"`` (leave the URDF's
        Coulomb friction out of the model, for URDFs one cannot edit).
    """

    path: Path
    name: str
    xacro: Path
    base_joint: str
    tip_frame: str
    task_axes: tuple[str, ...]
    gravity_parameter: str
    gravity_direction: tuple[float, float, float]
    springs: dict[str, str] = field(default_factory=dict)
    dampers: dict[str, str] = field(default_factory=dict)
    parameters: dict[str, Parameter] = field(default_factory=dict)
    initial: dict[str, float] = field(default_factory=dict)
    urdf_friction: str = "refuse"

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
            if name not in params:
                raise OscarmError(
                    f"unknown parameter {name!r} (known: {', '.join(self.parameters)})"
                )
            value = _number(raw, f"parameter {name!r}")
            _check_range(params[name].kind, value, f"parameter {name!r}")
            params[name] = replace(params[name], value=value)
        return replace(self, parameters=params)


def _number(raw: object, what: str) -> float:
    if isinstance(raw, bool):
        raise OscarmError(f"{what}: {raw!r} is not a number")
    if isinstance(raw, str):
        try:
            value = float(raw.strip())
        except ValueError:
            raise OscarmError(f"{what}: {raw!r} is not a number") from None
    elif isinstance(raw, (int, float)):
        value = float(raw)
    else:
        raise OscarmError(f"{what}: {raw!r} is not a number")
    if math.isnan(value):
        raise OscarmError(f"{what} is NaN")
    if math.isinf(value):
        raise OscarmError(f"{what} is infinite")
    return value


def _check_range(kind: str, value: float, what: str) -> None:
    lower, inclusive = KIND_RANGES[kind]
    if value < lower or (value == lower and not inclusive):
        op = ">=" if inclusive else ">"
        raise OscarmError(f"{what}: a {kind} must be {op} {lower:g} (got {value:g})")


def _table(data: dict, key: str, where: str) -> dict:
    value = data.get(key, {})
    if not isinstance(value, dict):
        raise OscarmError(f"{where}: [{key}] must be a table")
    return value


def parse_parameters(text: str, path: Path) -> ParameterSet:
    """Parse and validate the text of a parameter file (see :func:`load_parameters`)."""
    where = str(path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise OscarmError(f"{where}: invalid TOML: {exc}") from None

    model = _table(data, "model", where)
    for key in ("name", "xacro", "base_joint", "tip_frame"):
        if not isinstance(model.get(key), str) or not model[key]:
            raise OscarmError(f"{where}: [model] needs a string {key!r}")
    unknown = set(data) - {"model", "springs", "dampers", "parameters", "initial"}
    if unknown:
        raise OscarmError(f"{where}: unknown table(s) {', '.join(sorted(unknown))}")
    unknown = set(model) - set(MODEL_KEYS)
    if unknown:
        raise OscarmError(f"{where}: [model] has unknown key(s) {', '.join(sorted(unknown))} "
                          f"(known: {', '.join(MODEL_KEYS)})")
    friction = model.get("urdf_friction", "refuse")
    if friction not in ("refuse", "ignore"):
        raise OscarmError(f"{where}: [model] urdf_friction must be 'refuse' or 'ignore' (got {friction!r})")

    parameters: dict[str, Parameter] = {}
    for name, entry in _table(data, "parameters", where).items():
        what = f"{where}: parameter {name!r}"
        if not isinstance(entry, dict):
            raise OscarmError(f"{what} must be a table with value, unit, kind, source")
        missing = [k for k in ("value", "unit", "kind", "source") if k not in entry]
        if missing:
            raise OscarmError(f"{what} lacks {', '.join(missing)}")
        extra = set(entry) - {"value", "unit", "kind", "source", "note"}
        if extra:
            raise OscarmError(f"{what}: unknown field(s) {', '.join(sorted(extra))}")
        kind = entry["kind"]
        if kind not in KIND_RANGES:
            raise OscarmError(f"{what}: unknown kind {kind!r} (one of {', '.join(KIND_RANGES)})")
        if entry["source"] not in ("paper", "assumption"):
            raise OscarmError(f"{what}: source must be 'paper' or 'assumption'")
        value = _number(entry["value"], what)
        _check_range(kind, value, what)
        parameters[name] = Parameter(
            name, value, str(entry["unit"]), kind, entry["source"], str(entry.get("note", ""))
        )
    if not parameters:
        raise OscarmError(f"{where}: no [parameters]")

    def joint_map(key: str, kind: str) -> dict[str, str]:
        mapping = {}
        for joint, pname in _table(data, key, where).items():
            if pname not in parameters:
                raise OscarmError(f"{where}: [{key}] {joint} = {pname!r} is not a parameter")
            if parameters[pname].kind != kind:
                raise OscarmError(f"{where}: [{key}] {joint} = {pname!r} is not a {kind}")
            mapping[joint] = pname
        return mapping

    gravity = model.get("gravity", {})
    if not isinstance(gravity, dict) or "parameter" not in gravity or "direction" not in gravity:
        raise OscarmError(f"{where}: [model] gravity needs parameter and direction")
    if gravity["parameter"] not in parameters or parameters[gravity["parameter"]].kind != "gravity":
        raise OscarmError(f"{where}: gravity parameter {gravity['parameter']!r} is not a gravity parameter")
    direction = [_number(x, f"{where}: gravity direction") for x in gravity["direction"]]
    norm = math.sqrt(sum(x * x for x in direction))
    if len(direction) != 3 or abs(norm - 1.0) > 1e-12:
        raise OscarmError(f"{where}: gravity direction must be a unit 3-vector (got {direction})")

    axes = tuple(model.get("task_axes", ("x", "y")))
    if not axes or len(set(axes)) != len(axes) or any(a not in AXES for a in axes):
        raise OscarmError(f"{where}: task_axes must be distinct axes among x, y, z (got {axes})")

    initial = {str(joint): _number(value, f"{where}: [initial] {joint}")
               for joint, value in _table(data, "initial", where).items()}
    xacro = (path.parent / model["xacro"]).resolve()
    return ParameterSet(
        path=path,
        name=model["name"],
        xacro=xacro,
        base_joint=model["base_joint"],
        tip_frame=model["tip_frame"],
        task_axes=axes,
        gravity_parameter=gravity["parameter"],
        gravity_direction=(direction[0], direction[1], direction[2]),
        springs=joint_map("springs", "stiffness"),
        dampers=joint_map("dampers", "damping"),
        parameters=parameters,
        initial=initial,
        urdf_friction=friction,
    )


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
    path = Path(path) if path is not None else DEFAULT_PARAMS
    try:
        text = path.read_text()
    except OSError as exc:
        raise OscarmError(f"cannot read parameter file {path}: {exc.strerror}") from None
    pset = parse_parameters(text, path.resolve())
    return pset.with_values(overrides) if overrides else pset


def parse_assignments(items: list[str] | None) -> dict[str, str]:
    """Parse ``NAME=VALUE`` strings (the CLI's ``--set``) into a dict of raw strings."""
    out: dict[str, str] = {}
    for item in items or []:
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise OscarmError(f"--set expects NAME=VALUE (got {item!r})")
        out[name.strip()] = value
    return out
