"""Immutable, JSON-able records: what every stage's results are made of (a neutral module).

Results of oscarm (an :class:`~oscarm.experiment.Experiment`, a simulation, a grey table, a
tuning run) are values: once made they cannot be edited in place, so a result handed to a
report, a cache or another thread is the result that was computed. Their arrays are read-only
numpy arrays and their mappings are :class:`FrozenDict`. JSON has no NaN or infinity:
:func:`finite_or_none` and :func:`jsonable` turn undefined values into ``None``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, Iterator

import numpy as np


class FrozenDict(Mapping):
    """A read-only mapping that keeps insertion order, compares like a dict, hashes, pickles.

    ``types.MappingProxyType`` is read-only too, but it neither pickles (results travel to
    worker processes) nor hashes.
    """

    __slots__ = ("_data", "_hash")

    def __init__(self, *args, **kwargs):
        object.__setattr__(self, "_data", dict(*args, **kwargs))
        object.__setattr__(self, "_hash", None)

    def __getitem__(self, key):
        return self._data[key]

    def __iter__(self) -> Iterator:
        return iter(self._data)

    def __len__(self) -> int:
        return len(self._data)

    def __setattr__(self, name, value):
        raise AttributeError("FrozenDict is read-only")

    def __hash__(self) -> int:
        if self._hash is None:
            object.__setattr__(self, "_hash", hash(tuple(self._data.items())))
        return self._hash

    def __eq__(self, other) -> bool:
        return dict(self._data) == dict(other) if isinstance(other, Mapping) else NotImplemented

    def __repr__(self) -> str:
        return f"FrozenDict({self._data!r})"

    def __reduce__(self):
        return (FrozenDict, (self._data,))


def freeze_array(a, dtype=None) -> np.ndarray:
    """A read-only copy-free view of ``a`` as an ndarray (a copy where ``a`` is not an array)."""
    array = np.array(a, dtype=dtype) if dtype is not None or not isinstance(a, np.ndarray) else a.view()
    array.flags.writeable = False
    return array


def freeze(value: Any) -> Any:
    """Arrays to read-only arrays, mappings to FrozenDicts (recursively), lists to tuples."""
    if isinstance(value, np.ndarray):
        return freeze_array(value)
    if isinstance(value, Mapping):
        return FrozenDict((k, freeze(v)) for k, v in value.items())
    if isinstance(value, list):
        return tuple(freeze(v) for v in value)
    return value


def finite_or_none(x) -> float | None:
    """``float(x)``, or None for None, NaN and infinities (JSON has no NaN)."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def jsonable(value: Any) -> Any:
    """Mappings, sequences, arrays and numbers as plain JSON data; non-finite floats as None.

    For configuration, where an infinity means "none" (no torque limit), use
    :func:`config_value`, which keeps it.
    """
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return finite_or_none(value)
    return value


def config_value(value: Any) -> Any:
    """A configuration value for JSON: like :func:`jsonable`, but an infinity (a torque limit
    of none, say) is kept as ``"inf"``/``"-inf"`` rather than lost as None."""
    if isinstance(value, (float, np.floating)) and math.isinf(value):
        return "inf" if value > 0 else "-inf"
    if isinstance(value, Mapping):
        return {str(k): config_value(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [config_value(v) for v in value]
    return jsonable(value)
