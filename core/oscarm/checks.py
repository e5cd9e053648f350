"""Strict checks of user input, shared by every stage (a neutral module).

One rule for every file and call: a value has the type it is documented with. An integer is
accepted where a float belongs (TOML writes ``horizon = 2``), never the reverse; numpy's real
scalars (``np.float32``, ``np.int64``) count as the numbers they are; a boolean is never a
number and only a boolean is a boolean (``delay = "no"`` is refused, not read as true); an
enumerated option is one of its strings. An unknown name is refused with the nearest valid one.
Each failure raises one of :mod:`oscarm.errors`' classes with a one-line message naming the
culprit.
"""

from __future__ import annotations

import difflib
import math
import numbers
import os
import re
import tomllib
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from oscarm.errors import InvalidType, InvalidValue, file_problem

#: Model names become folder and lock-file names: no path separators, no leading dot.
MODEL_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*\Z")


def nearest(name: str, known: Iterable[str]) -> str:
    """`` (did you mean 'X'?)`` for the valid name nearest ``name``, or ``""`` if none is near."""
    close = difflib.get_close_matches(str(name), [str(k) for k in known], n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


def refuse_unknown(given: Iterable[str], known: Sequence[str], what: str, where: str = "") -> None:
    """Raise :class:`InvalidValue` for the first of ``given`` not in ``known``, naming the nearest.

    ``what`` names the kind of key (``"gain in [gains]"``), ``where`` the file, if any.
    """
    for name in given:
        if name not in known:
            prefix = f"{where}: " if where else ""
            raise InvalidValue(f"{prefix}unknown {what} {name!r}{nearest(name, known)}; known: {', '.join(map(str, known))}")


def number(raw: object, what: str, *, parse_strings: bool = False, finite: bool = True) -> float:
    """``raw`` as a float: an int, a float or a numpy real scalar (never a bool).

    ``parse_strings``: also read a string as a number (the command line's ``--set m1=0.6``).
    ``finite``: refuse infinities (NaN is always refused).
    """
    if isinstance(raw, str) and parse_strings:
        try:
            value = float(raw.strip())
        except ValueError:
            raise InvalidValue(f"{what}: {raw!r} is not a number") from None
    elif isinstance(raw, numbers.Real) and not isinstance(raw, (bool, np.bool_)):
        try:
            value = float(raw)
        except OverflowError:  # an integer beyond any double (TOML integers are unbounded)
            raise InvalidValue(f"{what}: {raw} is too large for a number") from None
    else:
        raise InvalidType(f"{what}: {raw!r} is not a number")
    if math.isnan(value):
        raise InvalidValue(f"{what} is NaN")
    if finite and math.isinf(value):
        raise InvalidValue(f"{what} is infinite")
    return value


def integer(raw: object, what: str, *, minimum: int | None = None, maximum: int | None = None) -> int:
    """``raw`` as an int (an int or a numpy integer, never a bool or a float), within bounds."""
    if not isinstance(raw, numbers.Integral) or isinstance(raw, (bool, np.bool_)):
        raise InvalidType(f"{what} must be an integer (got {raw!r})")
    value = int(raw)
    if (minimum is not None and value < minimum) or (maximum is not None and value > maximum):
        bounds = (f"between {minimum} and {maximum}" if minimum is not None and maximum is not None
                  else f">= {minimum}" if minimum is not None else f"<= {maximum}")
        raise InvalidValue(f"{what} must be an integer {bounds} (got {value})")
    return value


def boolean(raw: object, what: str) -> bool:
    """``raw`` if it is a boolean (Python's or numpy's); a string such as "no" is refused."""
    if isinstance(raw, (bool, np.bool_)):
        return bool(raw)
    raise InvalidType(f"{what} must be true or false (got {raw!r})")


def choice(raw: object, options: Sequence[str], what: str, where: str = "") -> str:
    """``raw`` if it is one of the strings ``options``, else one line naming the nearest.

    ``what`` names the option (``"mode"``), ``where`` the file or line, if any.
    """
    prefix = f"{where}: " if where else ""
    if not isinstance(raw, str):
        raise InvalidType(f"{prefix}{what} must be one of {', '.join(options)} (got {raw!r})")
    if raw not in options:
        raise InvalidValue(f"{prefix}unknown {what} {raw!r}{nearest(raw, options)}; one of {', '.join(options)}")
    return raw


def string(raw: object, what: str) -> str:
    """``raw`` if it is a non-empty string."""
    if not isinstance(raw, str) or not raw:
        raise InvalidType(f"{what} must be a non-empty string (got {raw!r})")
    return raw


def model_name(raw: object, what: str = "model name") -> str:
    """``raw`` if it is a valid model name (:data:`MODEL_NAME`: it names files and folders)."""
    name = string(raw, what)
    if not MODEL_NAME.match(name):
        raise InvalidValue(f"{what} {name!r} must match [A-Za-z0-9_][A-Za-z0-9_.-]* (it names the generated "
                           "folder and its lock file)")
    return name


def read_bytes(path: str | Path, what: str) -> bytes:
    """A file's bytes; :class:`~oscarm.errors.MissingFile` or :class:`~oscarm.errors.FileProblem`
    naming ``what`` where it cannot be read."""
    try:
        return Path(path).read_bytes()
    except OSError as exc:
        raise file_problem(exc, f"cannot read {what}") from None


def read_text(path: str | Path, what: str) -> str:
    """The text of a UTF-8 file (a leading byte-order mark, as Excel writes, is dropped).

    Raises :class:`~oscarm.errors.MissingFile` or :class:`~oscarm.errors.FileProblem` for a file
    that cannot be read and :class:`InvalidValue` for one that is not UTF-8, naming ``what``.
    """
    path = Path(path)
    data = read_bytes(path, what)
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InvalidValue(f"{what} {path} is not UTF-8 text (byte 0x{data[exc.start]:02x} at offset {exc.start})") from None


def max_threads() -> int:
    """The most threads one call may ask for: max(4 x the cores, 64)."""
    return max(4 * (os.cpu_count() or 1), 64)


def thread_count(raw: object, what: str = "nthreads") -> int:
    """A thread count, 1 <= n <= :func:`max_threads` (more would only exhaust the OS's threads)."""
    return integer(raw, what, minimum=1, maximum=max_threads())


#: Allowed range per parameter kind: (lower bound, whether the bound itself is allowed). The one
#: table: the parameter files (oscarm.urdf.params) and the compiled models' run-time parameters
#: (oscarm.runtime.library, which may not import oscarm.urdf) are both checked against it.
KIND_RANGES: dict[str, tuple[float, bool]] = {
    "mass": (0.0, False),
    "length": (0.0, False),
    "range": (0.0, False),
    "stiffness": (0.0, True),
    "damping": (0.0, True),
    "gravity": (0.0, True),
}


def in_kind_range(value: float, kind: str, what: str) -> float:
    """``value`` if it lies in the range of its parameter ``kind`` (:data:`KIND_RANGES`), else
    :class:`InvalidValue` naming ``what``, e.g. ``"m2: a mass must be > 0 (got -0.3)"``.

    ``value`` is a finite float (in the kind's SI unit); a kind not in the table has no range.
    """
    if kind in KIND_RANGES:
        lower, inclusive = KIND_RANGES[kind]
        if value < lower or (value == lower and not inclusive):
            raise InvalidValue(f"{what}: a {kind} must be {'>=' if inclusive else '>'} {lower:g} (got {value:g})")
    return value


def parse_toml(text: str, where: str) -> dict:
    """The tables of a TOML document; :class:`InvalidValue` naming ``where`` for invalid TOML."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InvalidValue(f"{where}: invalid TOML: {exc}") from None
