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

**Several responses** (:func:`multi_response_grades`, form ``"range"``): grey relational
analysis is usually applied over several responses of each design, and the paper's Section 5.2
judges settling time and steady-state error beside the RMS. For design j and response r
(:data:`RESPONSES`, smaller is better for each), over the whole table:
x*_jr = (max_r - x_jr) / (max_r - min_r) (1 where max_r = min_r), Delta_jr = 1 - x*_jr,
gamma_jr = (Delta_min + zeta Delta_max) / (Delta_jr + zeta Delta_max) with Delta_min, Delta_max
over all j and r, and the design's grade g_j = sum_r w_r gamma_jr (weights normalised to sum
1; every gamma_jr = 1 when Delta_max = 0). A family's Gamma is the mean g_j of its designs and
ranks the gains as Eq. 29 does. A diverged design has no grade and is left out of the ranges
and of its family's Gamma. With one response, a design's grade is its gamma.
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

import oscarm.checks as checks
from oscarm.errors import InvalidType, InvalidValue
from oscarm.records import FrozenDict, finite_or_none, freeze, jsonable

FORMS = ("paper", "deng", "range")
#: The responses a design can be graded on (each smaller is better): the swept axis's RMS error
#: (Eq. 24, m), 2 % settling time (s; the horizon when it never settles), overshoot (a fraction
#: of the step; 0 when none), steady-state error (m), the base's RMS vibration (m or rad) and the
#: actuators' mean RMS effort (N or N m). On a base of several joints, ``base_rms:<joint>`` is
#: one joint's RMS motion (m or rad; :data:`BASE_JOINT_RESPONSE`).
RESPONSES = ("rms", "settling_time", "overshoot", "steady_state_error", "base_rms", "effort_rms")
#: The prefix of a response naming one base joint: ``base_rms:heave``.
BASE_JOINT_RESPONSE = "base_rms:"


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
    #: Per response: its value, and (form "range") x*, Delta and gamma.
    responses: Mapping[str, Mapping[str, float]] = FrozenDict()
    #: The design's grade g_j (its gamma with one response); NaN where diverged.
    grade: float = float("nan")
    #: Whether its loop as simulated passes the stability test (Eq. 22, and Jury's when sampled:
    #: :mod:`oscarm.stability`); a design that fails is not run and counts as diverged. None
    #: where nothing tested it (grades of given measurements, ``oscarm gra``).
    discrete_stable: bool | None = None

    def __post_init__(self):
        object.__setattr__(self, "gains", FrozenDict(self.gains))
        object.__setattr__(self, "responses", freeze({r: dict(v) for r, v in self.responses.items()}))

    def as_dict(self) -> dict:
        """JSON-able: SI units, None where undefined."""
        clean = finite_or_none
        return {"gains": dict(self.gains), "x_j": clean(self.x_j), "x_i": clean(self.x_i),
                "delta": clean(self.delta), "gamma": clean(self.gamma), "diverged": self.diverged,
                "grade": clean(self.grade), "discrete_stable": self.discrete_stable,
                "responses": {r: {k: clean(v) for k, v in d.items()} for r, d in self.responses.items()}}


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
    form : {"paper", "deng", "range"}
    responses : tuple of str
        The responses graded (:data:`RESPONSES`); ``("rms",)`` for Tables 1-2.
    weights : tuple of float
        Their weights, normalised to sum 1.
    """

    families: Mapping[str, tuple[Design, ...]]
    Gamma: Mapping[str, float]
    rank: Mapping[str, int]
    delta_min: float
    delta_max: float
    zeta: float
    form: str
    provenance: Mapping = FrozenDict()
    responses: tuple[str, ...] = ("rms",)
    weights: tuple[float, ...] = (1.0,)

    def __post_init__(self):
        object.__setattr__(self, "families", FrozenDict((f, tuple(ds)) for f, ds in self.families.items()))
        for name in ("Gamma", "rank", "provenance"):
            object.__setattr__(self, name, freeze(dict(getattr(self, name))))
        object.__setattr__(self, "responses", tuple(self.responses))
        object.__setattr__(self, "weights", tuple(float(w) for w in self.weights))

    def best(self) -> Design:
        """The design of largest grade over the whole table (the first of equals, in family and
        sweep order)."""
        designs = [d for ds in self.families.values() for d in ds if np.isfinite(d.grade)]
        return max(designs, key=lambda d: d.grade)

    def as_dict(self) -> dict:
        """The JSON of ``oscarm sweep --json`` and ``oscarm gra --json``."""
        return {
            "families": {f: [d.as_dict() for d in ds] for f, ds in self.families.items()},
            "Gamma": dict(self.Gamma),
            "rank": dict(self.rank),
            "delta_min": self.delta_min,
            "delta_max": self.delta_max,
            "responses": list(self.responses),
            "weights": list(self.weights),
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
    zeta = _zeta(zeta)
    checks.choice(form, FORMS, "form")
    if form == "range":
        return multi_response_grades({f: [{"rms": x} for x in v] for f, v in _mapping(families, "families").items()},
                                     ("rms",), gains=gains, zeta=zeta, diverged=diverged)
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
            designs.append(Design(name, g, x_j, float(x_i), float(delta), float(gamma), bool(flag),
                                  {"rms": {"value": x_j}}, float(gamma)))
        table[name] = designs
        Gamma[name] = float(np.mean(gammas))  # Eq. 29
    order = sorted(Gamma, key=lambda f: -Gamma[f])
    rank = {f: order.index(f) + 1 for f in Gamma}
    return GreyTable(table, Gamma, rank, delta_min, delta_max, zeta, form)


def _zeta(zeta) -> float:
    zeta = checks.number(zeta, "zeta")
    if not (0.0 <= zeta <= 1.0):
        raise InvalidValue(f"zeta must be in [0, 1] (got {zeta})")
    return zeta


def _mapping(mapping, what: str):
    if not isinstance(mapping, Mapping):
        raise InvalidType(f"{what} is a mapping of family names to sequences (got {type(mapping).__name__})")
    return mapping


def response_weights(responses: Sequence[str],
                     weights: Sequence[float] | None = None) -> tuple[tuple[str, ...], tuple[float, ...]]:
    """Check response names (:data:`RESPONSES`, each once) and their weights; normalise the weights.

    Parameters
    ----------
    responses : sequence of str
    weights : sequence of float, optional
        One per response, >= 0, not all 0 (default: equal).

    Returns
    -------
    (tuple of str, tuple of float)
        The responses and the weights, summing to 1.
    """
    if isinstance(responses, str) or not responses:
        raise InvalidValue(f"responses is a non-empty sequence of names ({', '.join(RESPONSES)})")
    responses = tuple(responses)
    for r in responses:
        if not (isinstance(r, str) and r.startswith(BASE_JOINT_RESPONSE) and len(r) > len(BASE_JOINT_RESPONSE)):
            checks.choice(r, RESPONSES, "response")  # a joint's name is checked against the kernel's base
    if len(set(responses)) != len(responses):
        raise InvalidValue(f"a response is named twice ({', '.join(responses)})")
    if weights is None:
        return responses, tuple(1.0 / len(responses) for _ in responses)
    w = [checks.number(x, "a response weight") for x in weights]
    if len(w) != len(responses):
        raise InvalidValue(f"{len(w)} weights for {len(responses)} responses ({', '.join(responses)})")
    if any(x < 0 for x in w) or sum(w) <= 0:
        raise InvalidValue(f"response weights must be >= 0 and not all 0 (got {', '.join(f'{x:g}' for x in w)})")
    return responses, tuple(x / sum(w) for x in w)


def multi_response_grades(
    families: Mapping[str, Sequence[Mapping[str, float]]],
    responses: Sequence[str],
    weights: Sequence[float] | None = None,
    *,
    gains: Mapping[str, Sequence[Mapping]] | None = None,
    zeta: float = 0.5,
    diverged: Mapping[str, Sequence[bool]] | None = None,
) -> GreyTable:
    """Grade gain families over several responses (form ``"range"``, the module docstring).

    Parameters
    ----------
    families : mapping of str to sequence of mapping
        Per family, each design's response values by name (units of :data:`RESPONSES`), in
        sweep order. A NaN in any of them marks a diverged design.
    responses : sequence of str
        The responses graded, from :data:`RESPONSES`.
    weights : sequence of float, optional
        One per response (normalised; default equal).
    gains, zeta, diverged :
        As :func:`grey_relational_grades`.

    Returns
    -------
    GreyTable
        Form ``"range"``; each design's ``grade`` g_j and per-response value, x*, Delta and
        gamma; ``x_j`` the RMS where graded (else NaN), ``x_i``, ``delta``, ``gamma`` NaN.

    Raises
    ------
    OscarmError
        For a family with fewer than two designs, a missing or negative response value, bad
        weights, or every design diverged.
    """
    zeta = _zeta(zeta)
    if zeta == 0:
        raise InvalidValue("zeta must be > 0 in the range form: there Delta_min is 0, so zeta = 0 leaves gamma "
                           "undefined at each response's best design")
    responses, weights = response_weights(responses, weights)
    for what, mapping in (("families", families), ("gains", gains), ("diverged", diverged)):
        if mapping is not None:
            _mapping(mapping, what)
    if not families:
        raise InvalidValue("no gain families to grade")
    values: dict[str, np.ndarray] = {}
    flags: dict[str, np.ndarray] = {}
    for name, rows in families.items():
        if isinstance(rows, (str, bytes)) or not isinstance(rows, (Sequence, np.ndarray)):
            raise InvalidType(f"family {name!r}: a sequence of designs' responses (got {rows!r})")
        if len(rows) < 2:
            raise InvalidValue(f"family {name!r} has {len(rows)} design(s); grey relational analysis needs at least 2")
        table = np.empty((len(rows), len(responses)))
        for k, row in enumerate(rows):
            if not isinstance(row, Mapping):
                raise InvalidType(f"family {name!r}, design {k}: responses by name (got {row!r})")
            for r, response in enumerate(responses):
                if response not in row:
                    raise InvalidValue(f"family {name!r}, design {k}: no {response} value")
                v = row[response]
                if isinstance(v, (bool, np.bool_)) or not isinstance(v, numbers.Real):
                    raise InvalidType(f"family {name!r}, design {k}: {response} is a number (got {v!r})")
                table[k, r] = float(v)
        for what, mapping in (("gains", gains), ("diverged", diverged)):
            if mapping and name in mapping and len(mapping[name]) != len(rows):
                raise InvalidValue(f"family {name!r}: {len(mapping[name])} {what} entries for {len(rows)} designs")
        flag = np.array([checks.boolean(f, f"family {name!r}: a diverged flag") for f in diverged[name]], dtype=bool) \
            if diverged and name in diverged else np.zeros(len(rows), bool)
        flag |= ~np.isfinite(table).all(axis=1)
        if np.any(table[~flag] < 0):
            raise InvalidValue(f"family {name!r}: response values must be >= 0 (each smaller is better)")
        if flag.all():
            raise InvalidValue(f"family {name!r}: every design diverged")
        values[name], flags[name] = table, flag
    kept = np.vstack([values[f][~flags[f]] for f in values])
    high, low = kept.max(axis=0), kept.min(axis=0)
    span = high - low

    def normalised(x):
        return np.where(span > 0, (high - x) / np.where(span > 0, span, 1.0), 1.0)

    delta_min = float((1.0 - normalised(kept)).min())
    delta_max = float((1.0 - normalised(kept)).max())
    w = np.asarray(weights)
    table_out: dict[str, list[Design]] = {}
    Gamma: dict[str, float] = {}
    for name, x in values.items():
        x_star = normalised(np.where(flags[name][:, None], np.nan, x))  # a diverged design has no grade
        delta = 1.0 - x_star
        if delta_max == 0:
            gamma = np.ones_like(delta)
        else:
            gamma = (delta_min + zeta * delta_max) / (delta + zeta * delta_max)
        grade = np.where(flags[name], np.nan, gamma @ w)
        designs = []
        for k in range(x.shape[0]):
            bad = bool(flags[name][k])
            detail = {r: {"value": float(x[k, i]), "normalised": np.nan if bad else float(x_star[k, i]),
                          "delta": np.nan if bad else float(delta[k, i]), "gamma": np.nan if bad else float(gamma[k, i])}
                      for i, r in enumerate(responses)}
            x_j = float(x[k, responses.index("rms")]) if "rms" in responses else float("nan")
            g = dict(gains[name][k]) if gains and name in gains else {}
            designs.append(Design(name, g, x_j, float("nan"), float("nan"), float("nan"), bad, detail, float(grade[k])))
        table_out[name] = designs
        Gamma[name] = float(np.nanmean(grade))
    order = sorted(Gamma, key=lambda f: -Gamma[f])
    rank = {f: order.index(f) + 1 for f in Gamma}
    return GreyTable(table_out, Gamma, rank, delta_min, delta_max, zeta, "range", responses=responses, weights=weights)
