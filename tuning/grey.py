"""Grey relational analysis of gain sweeps, exactly as the paper's Eqs. 24-29.

A *family* is a one-at-a-time sweep of one gain (Tables 1-2: Kp 10..40, then Kd, then Ki). For
each design j:

- Eq. 24: x_j, the RMS Cartesian tracking error over the samples, in metres;
- Eq. 25: within its family, x_i = min(x_j) / x_j (1 for the family's best design);
- Eq. 26: Delta_ij = |x_i - x_j|;
- Eq. 27: Delta_min and Delta_max over the whole table (all families);
- Eq. 28: gamma = (Delta_min + zeta Delta_max) / (Delta_ij + zeta Delta_max), zeta in [0, 1]
  the *distinguishing coefficient* (0.5 by default; not the damping ratio of Eq. 23);
- Eq. 29: Gamma, the mean gamma of a family; rank 1 is the largest Gamma.

No intermediate rounding. Note that Eq. 26 subtracts an RMS in metres from a dimensionless ratio,
so the paper's grades change with the unit of x_j; x_j is always in metres here (the paper's
unit, with which Tables 1-2 reproduce). The textbook (Deng) form is offered beside it:
Delta = |1 - x_i|, the distance of the normalised series from the ideal reference, which is
unit-free.

A diverged design has no x_j: it gets x_i = 0, is flagged, and takes no part in Delta_min and
Delta_max. In the paper's form its Delta is undefined and it is left out of its family's
Gamma; in the Deng form Delta = 1 and it counts (as the worst possible design).
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

import oscarm.checks as checks
from oscarm.errors import InvalidType, InvalidValue
from oscarm.records import FrozenDict, finite_or_none, freeze, jsonable

FORMS = ("paper", "deng")


@dataclass(frozen=True)
class Design:
    """One row of a grey relational table (immutable)."""

    family: str
    gains: Mapping[str, float]
    x_j: float
    x_i: float
    delta: float
    gamma: float
    diverged: bool = False

    def __post_init__(self):
        object.__setattr__(self, "gains", FrozenDict(self.gains))

    def as_dict(self) -> dict:
        """JSON-able: SI units, None where undefined."""
        clean = finite_or_none
        return {"gains": dict(self.gains), "x_j": clean(self.x_j), "x_i": clean(self.x_i),
                "delta": clean(self.delta), "gamma": clean(self.gamma), "diverged": self.diverged}


@dataclass(frozen=True)
class GreyTable:
    """Grey relational grades of gain families (Eqs. 24-29).

    Immutable: its mappings are read-only and each family's designs a tuple.

    Attributes
    ----------
    families : mapping of str to tuple of Design
        Each family's designs in sweep order.
    Gamma : mapping of str to float
        Grey relational grade per family (Eq. 29).
    rank : mapping of str to int
        1 for the largest Gamma.
    delta_min, delta_max : float
        Eq. 27, over the whole table.
    zeta : float
        Distinguishing coefficient of Eq. 28.
    form : {"paper", "deng"}
    """

    families: Mapping[str, tuple[Design, ...]]
    Gamma: Mapping[str, float]
    rank: Mapping[str, int]
    delta_min: float
    delta_max: float
    zeta: float
    form: str
    provenance: Mapping = FrozenDict()

    def __post_init__(self):
        object.__setattr__(self, "families", FrozenDict((f, tuple(ds)) for f, ds in self.families.items()))
        for name in ("Gamma", "rank", "provenance"):
            object.__setattr__(self, name, freeze(dict(getattr(self, name))))

    def as_dict(self) -> dict:
        """The JSON of ``oscarm sweep --json`` and ``oscarm gra --json``."""
        return {
            "families": {f: [d.as_dict() for d in ds] for f, ds in self.families.items()},
            "Gamma": dict(self.Gamma),
            "rank": dict(self.rank),
            "delta_min": self.delta_min,
            "delta_max": self.delta_max,
            "provenance": {"zeta": self.zeta, "form": self.form, **jsonable(self.provenance)},
        }


def grey_relational_grades(
    families: Mapping[str, Sequence[float]],
    gains: Mapping[str, Sequence[Mapping]] | None = None,
    *,
    zeta: float = 0.5,
    form: str = "paper",
    diverged: Mapping[str, Sequence[bool]] | None = None,
) -> GreyTable:
    """Grade gain families by grey relational analysis (Eqs. 25-29).

    Parameters
    ----------
    families : mapping of str to sequence of float
        Per family (e.g. ``"Kp"``), the RMS tracking errors x_j of its designs in metres (Eq. 24),
        in sweep order. NaN marks a diverged design.
    gains : mapping of str to sequence of dict, optional
        The gains of each design, recorded in the table (e.g. ``{"Kp": 10, "Kd": 10, "Ki": 0}``).
    zeta : float, default 0.5
        Distinguishing coefficient of Eq. 28, in [0, 1].
    form : {"paper", "deng"}, default "paper"
        ``"paper"``: Delta = |x_i - x_j| (Eq. 26). ``"deng"``: Delta = |1 - x_i|, unit-free.
    diverged : mapping of str to sequence of bool, optional
        Flags of diverged designs (also implied by a non-finite x_j).

    Returns
    -------
    GreyTable

    Raises
    ------
    OscarmError
        For a family with fewer than two designs, zeta outside [0, 1], an unknown form, or a
        zero or negative x_j.
    """
    zeta = checks.number(zeta, "zeta")
    if not (0.0 <= zeta <= 1.0):
        raise InvalidValue(f"zeta must be in [0, 1] (got {zeta})")
    checks.choice(form, FORMS, "form")
    for what, mapping in (("families", families), ("gains", gains), ("diverged", diverged)):
        if mapping is not None and not isinstance(mapping, Mapping):
            raise InvalidType(f"{what} is a mapping of family names to sequences (got {type(mapping).__name__})")
    if not families:
        raise InvalidValue("no gain families to grade")
    rows: dict[str, list[tuple[float, float, bool]]] = {}
    for name, values in families.items():
        if isinstance(values, (str, bytes)) or np.ndim(values) != 1:
            raise InvalidType(f"family {name!r}: x_j is a sequence of numbers (got {values!r})")
        # NaN is allowed here (it marks a diverged design); strings and booleans are not numbers.
        if any(isinstance(v, (bool, np.bool_)) or not isinstance(v, numbers.Real) for v in values):
            raise InvalidType(f"family {name!r}: x_j is a sequence of numbers (got {list(values)!r})")
        x = np.asarray(values, dtype=float)
        if x.size < 2:
            raise InvalidValue(f"family {name!r} has {x.size} design(s); grey relational analysis needs at least 2")
        for what, mapping in (("gains", gains), ("diverged", diverged)):
            if mapping and name in mapping and len(mapping[name]) != x.size:
                raise InvalidValue(f"family {name!r}: {len(mapping[name])} {what} entries for {x.size} x_j")
        flags = np.array([checks.boolean(f, f"family {name!r}: a diverged flag") for f in diverged[name]], dtype=bool) \
            if diverged and name in diverged else np.zeros(x.size, bool)
        flags = flags | ~np.isfinite(x)
        if np.any(x[~flags] <= 0):
            raise InvalidValue(f"family {name!r}: x_j must be > 0 (an RMS error in metres)")
        if flags.all():
            raise InvalidValue(f"family {name!r}: every design diverged")
        best = x[~flags].min()
        x_i = np.where(flags, 0.0, best / np.where(flags, 1.0, x))  # Eq. 25
        if form == "paper":
            delta = np.where(flags, np.nan, np.abs(x_i - x))  # Eq. 26
        else:
            delta = np.abs(1.0 - x_i)
        rows[name] = list(zip(x_i, delta, flags))
    finite = [d for r in rows.values() for (_, d, f) in r if not f]
    delta_min, delta_max = float(min(finite)), float(max(finite))  # Eq. 27
    table: dict[str, list[Design]] = {}
    Gamma: dict[str, float] = {}
    for name, r in rows.items():
        designs = []
        gammas = []
        for k, (x_i, delta, flag) in enumerate(r):
            if np.isnan(delta):
                gamma = float("nan")
            elif delta + zeta * delta_max == 0:
                gamma = 1.0  # every Delta is 0: all designs equal the reference
            else:
                gamma = (delta_min + zeta * delta_max) / (delta + zeta * delta_max)  # Eq. 28
            if not np.isnan(gamma):
                gammas.append(gamma)
            x_j = float(np.asarray(families[name], dtype=float)[k])
            g = dict(gains[name][k]) if gains and name in gains else {}
            designs.append(Design(name, g, x_j, float(x_i), float(delta), float(gamma), bool(flag)))
        table[name] = designs
        Gamma[name] = float(np.mean(gammas))  # Eq. 29
    order = sorted(Gamma, key=lambda f: -Gamma[f])
    rank = {f: order.index(f) + 1 for f in Gamma}
    return GreyTable(table, Gamma, rank, delta_min, delta_max, zeta, form)
