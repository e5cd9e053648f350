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
from typing import Any

import numpy as np

from oscarm.errors import InvalidType


class FrozenDict(dict):
    """A dict that cannot be edited: hashable, picklable, and JSON-serialisable as a dict.

    ``types.MappingProxyType`` is read-only too, but it neither pickles (results travel to
    worker processes), hashes, nor serialises to JSON.
    """

    __slots__ = ()

    def __new__(cls, *args, **kwargs):
        self = dict.__new__(cls)
        dict.__init__(self, *args, **kwargs)
        return self

    def __init__(self, *args, **kwargs):
        pass  # filled by __new__: calling __init__ again cannot add keys

    def _read_only(self, *args, **kwargs):
        raise TypeError("this mapping is read-only (results and experiments are immutable; "
                        "make a new one, e.g. with dataclasses.replace)")

    __setitem__ = __delitem__ = __ior__ = clear = pop = popitem = setdefault = update = _read_only

    def __hash__(self) -> int:
        return hash(frozenset(self.items()))  # like equality, independent of the order

    def __repr__(self) -> str:
        return f"FrozenDict({dict.__repr__(self)})"

    def __reduce__(self):
        return (FrozenDict, (dict(self),))


def freeze_array(a, dtype=None) -> np.ndarray:
    """``a`` as an array that cannot be written, nor made writable again.

    A read-only view of read-only data is returned as it is; anything else is copied first (so
    the caller's array is left alone) and a read-only view of the copy returned: numpy refuses
    to make a view writable when its base is not.
    """
    if (isinstance(a, np.ndarray) and (dtype is None or a.dtype == np.dtype(dtype)) and not a.flags.writeable
            and a.base is not None and not getattr(a.base, "flags", a.flags).writeable):
        return a
    if dtype is not None and np.dtype(dtype).kind == "f":
        kind = (a if isinstance(a, np.ndarray) else np.asarray(a)).dtype.kind
        if kind not in "fiu":  # numpy would read "1" as 1.0 and True as 1.0
            raise InvalidType(f"expected an array of real numbers, got {kind!r} ({np.asarray(a).dtype}) data")
    owner = np.array(a, dtype=dtype, copy=True)
    owner.flags.writeable = False
    return owner.view()


def freeze(value: Any) -> Any:
    """Arrays to read-only arrays, mappings to FrozenDicts (recursively), lists to tuples."""
    if isinstance(value, np.ndarray):
        return freeze_array(value)
    if isinstance(value, Mapping):
        return FrozenDict((k, freeze(v)) for k, v in value.items())
    if isinstance(value, list):
        return tuple(freeze(v) for v in value)
    return value


def same(a: Any, b: Any) -> bool:
    """Whether two values hold the same data: arrays element for element (NaN equal to NaN, as a
    rerun's diverged designs are), mappings key for key, sequences item for item."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        if a.shape != b.shape or a.dtype.kind != b.dtype.kind:
            return False
        return bool(np.array_equal(a, b, equal_nan=a.dtype.kind in "fc"))
    if isinstance(a, Mapping) and isinstance(b, Mapping):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    return bool(a == b)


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
