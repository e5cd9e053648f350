"""Gain sweeps through the batched compiled closed loop, graded by grey relational analysis.

The paper's Tables 1-2 vary one gain at a time on one task axis, the others held:

- Kp family: Kp = 10, 20, 30, 40 with Kd = 10, Ki = 0;
- Kd family: Kd = 10, 20, 30, 40 with Kp = 40, Ki = 0;
- Ki family: Ki = 10, 20, 30, 40 with Kp = 40, Kd = 10.

Every design of every family runs in one batched call of the compiled kernel, metrics only, and
x_j (Eq. 24) is the RMS error of the swept axis. The other axes keep the default gains
(:data:`oscarm.experiment.DEFAULT_GAINS`: Kp = 40, Kd = 10, Ki = 0).
"""

from __future__ import annotations

import csv
import math
from dataclasses import replace
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

import oscarm.checks as checks
from oscarm.errors import InvalidValue
from oscarm.experiment import DEFAULT_GAINS, Gains
from oscarm.runtime.simulation import BoundLoop
from oscarm.tuning.grey import GreyTable, grey_relational_grades

#: Tables 1-2: family -> (swept gain, values, held gains). The tables hold the gains they do
#: not sweep at the default gains (Kp = 40, Kd = 10, Ki = 0), so nothing more is held here.
TABLE_FAMILIES: dict[str, tuple[str, tuple[float, ...], dict[str, float]]] = {
    "Kp": ("Kp", (10.0, 20.0, 30.0, 40.0), {}),
    "Kd": ("Kd", (10.0, 20.0, 30.0, 40.0), {}),
    "Ki": ("Ki", (10.0, 20.0, 30.0, 40.0), {}),
}
#: The x_j columns of Tables 1 (X) and 2 (Y), m.
PAPER_X_J = {
    "x": {"Kp": (0.00756, 0.00560, 0.00477, 0.00430), "Kd": (0.00430, 0.00536, 0.00638, 0.00730),
          "Ki": (0.00433, 0.00441, 0.00448, 0.00455)},
    "y": {"Kp": (0.01707, 0.01265, 0.01079, 0.00973), "Kd": (0.00973, 0.01211, 0.01442, 0.01647),
          "Ki": (0.00982, 0.00999, 0.01016, 0.01032)},
}
#: The gain families of the outer-loop PID (Eq. 18).
GAIN_FAMILIES = ("Kp", "Kd", "Ki")


def axis_gains(simulator: BoundLoop, axis: str, Kp, Kd, Ki) -> tuple[Gains, int]:
    """Designs that vary one task axis's gains, the other axes held at the default gains.

    Returns the Gains (one row per design) and the axis's index.
    """
    axes = tuple(simulator.task_axes)
    if axis not in axes:
        raise InvalidValue(f"unknown axis {axis!r} (one of {', '.join(axes)})")
    a, m, n = axes.index(axis), len(axes), len(Kp)
    G = {g: np.full((n, m), DEFAULT_GAINS[g]) for g in GAIN_FAMILIES}
    G["Kp"][:, a], G["Kd"][:, a], G["Ki"][:, a] = Kp, Kd, Ki
    return Gains(G["Kp"], G["Kd"], G["Ki"]), a


def family_designs(families: Mapping[str, tuple[str, Sequence[float], Mapping[str, float]]] = TABLE_FAMILIES):
    """The gains of each design, per family: {family: [{"Kp": .., "Kd": .., "Ki": ..}, ...]}."""
    out = {}
    for name, (gain, values, held) in families.items():
        out[name] = [{**DEFAULT_GAINS, **held, gain: float(v)} for v in values]
    return out


def sweep(axis: str = "x", *, simulator: BoundLoop, families=TABLE_FAMILIES, zeta: float = 0.5,
          form: str = "paper") -> GreyTable:
    """Run the one-at-a-time families on one task axis and grade them (Eqs. 24-29).

    Parameters
    ----------
    axis : str
        Task axis whose gains are swept and whose RMS error is x_j (``"x"`` or ``"y"``).
    simulator : BoundLoop
        The kernel, experiment and plant to run (an :class:`oscarm.simulation.Simulator`, or
        :meth:`oscarm.runtime.ClosedLoop.bind` of a loaded kernel).
    families : mapping, optional
        Family -> (swept gain, values, held gains); default the paper's (:data:`TABLE_FAMILIES`).
    zeta, form :
        See :func:`oscarm.tuning.grey.grey_relational_grades`.

    Returns
    -------
    GreyTable
        With each design's gains and ``diverged`` flag; designs that violate Eq. 22, or whose
        sampled loop fails Jury's test (:mod:`oscarm.stability`), are flagged as diverged
        without being simulated.
    """
    sim = simulator
    designs = family_designs(families)
    flat = [g for gs in designs.values() for g in gs]
    gains, a = axis_gains(sim, axis, [g["Kp"] for g in flat], [g["Kd"] for g in flat], [g["Ki"] for g in flat])
    # Eq. 22, and the loop as simulated (Jury's test when sampled): an unstable design is not run.
    stable = gains.routh_stable().all(axis=1) & sim.stability(gains).designs_stable
    x_j = np.full(len(flat), np.nan)
    diverged = ~stable
    if stable.any():
        result = sim.run(Gains(gains.Kp[stable], gains.Kd[stable], gains.Ki[stable]), store_trajectories=False)
        x_j[stable] = result.metrics["rms"][:, a]
        diverged[stable] = result.metrics["diverged"]
    values, flags, k = {}, {}, 0
    for name, gs in designs.items():
        values[name] = list(x_j[k:k + len(gs)])
        flags[name] = list(diverged[k:k + len(gs)])
        k += len(gs)
    table = grey_relational_grades(values, designs, zeta=zeta, form=form, diverged=flags)
    return replace(table, provenance={
        "axis": axis, "experiment": {"reference": sim.experiment.reference, "step": list(sim.experiment.step),
                                     "horizon": sim.experiment.horizon, "T": sim.experiment.T,
                                     "mode": sim.experiment.mode, "controller": sim.experiment.label},
        "kernel": str(sim.loop.folder), "kernel_hash": sim.loop.hash,
        "variant": "parametric" if sim.loop.parametric else "baked",
        "model": sim.loop.manifest["model"], "parameters": dict(zip(sim.parameter_names, sim.p_plant.tolist())),
    })


def read_measurements(path: str | Path) -> tuple[dict[str, list[float]], dict[str, list[dict]]]:
    """Read a CSV of measurements: header ``family,gain,value,x_j``, one row per design.

    Returns (x_j by family, gains by family) in file order.

    Raises
    ------
    OscarmError
        For a missing file or column, a non-numeric, zero, negative or NaN value.
    """
    path = Path(path)
    # Excel's "CSV UTF-8" starts with a byte-order mark, which read_text drops.
    text = checks.read_text(path, "measurements file")
    reader = csv.DictReader(text.splitlines())
    required = ["family", "gain", "value", "x_j"]
    if reader.fieldnames is None or any(c not in reader.fieldnames for c in required):
        missing = [c for c in required if reader.fieldnames is None or c not in reader.fieldnames]
        raise InvalidValue(f"{path}: missing column(s) {', '.join(missing)} (header must be family,gain,value,x_j)")
    x: dict[str, list[float]] = {}
    gains: dict[str, list[dict]] = {}
    seen: dict[tuple[str, float], int] = {}
    for line, row in enumerate(reader, start=2):
        if None in row or any(row[c] is None for c in required):
            raise InvalidValue(f"{path}:{line}: expected the 4 columns family,gain,value,x_j")
        family, gain = row["family"].strip(), row["gain"].strip()
        if not family or not gain:
            raise InvalidValue(f"{path}:{line}: empty family or gain")
        for what, name in (("family", family), ("gain", gain)):
            checks.choice(name, GAIN_FAMILIES, what, f"{path}:{line}")
        if gain != family:
            # A family is the sweep of one gain (Tables 1-2): its rows vary that gain.
            raise InvalidValue(f"{path}:{line}: a row of family {family} varies {gain}; a family's rows vary its own "
                               "gain")
        value = checks.number(row["value"], f"{path}:{line}: value", parse_strings=True)
        if value < 0 or (value == 0 and gain != "Ki"):  # Eq. 22: kp, kd > 0, ki >= 0
            raise InvalidValue(f"{path}:{line}: {gain} = {value:g}: {gain} must be {'>= 0' if gain == 'Ki' else '> 0'}")
        x_j = checks.number(row["x_j"], f"{path}:{line}: x_j", parse_strings=True)
        if x_j <= 0:
            raise InvalidValue(f"{path}:{line}: x_j must be > 0 (an RMS error in metres), got {x_j:g}")
        if (family, value) in seen:
            raise InvalidValue(f"{path}:{line}: {family} = {value:g} repeats line {seen[family, value]}")
        seen[family, value] = line
        x.setdefault(family, []).append(x_j)
        gains.setdefault(family, []).append({gain: value})
    if not x:
        raise InvalidValue(f"{path}: no rows")
    return x, gains


def table_markdown(table: GreyTable, paper: Mapping[str, Sequence[float]] | None = None) -> str:
    """The table as Markdown, the paper's x_j beside ours when given."""
    head = ("| family | design | x_j [m] |" + (" paper x_j [m] | ours - paper [%] |" if paper else "")
            + " x_i | Delta | gamma | Gamma | rank |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for family, designs in table.families.items():
        for k, d in enumerate(designs):
            gains = ", ".join(f"{g}={v:g}" for g, v in d.gains.items())
            def fmt(v):
                return "diverged" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.5f}"
            row = f"| {family if k == 0 else ''} | {gains} | {fmt(d.x_j)} |"
            if paper:
                diff = 100 * (d.x_j - paper[family][k]) / paper[family][k] if math.isfinite(d.x_j) else float("nan")
                row += f" {paper[family][k]:.5f} | {diff:+.1f} |"
            row += f" {fmt(d.x_i)} | {fmt(d.delta)} | {fmt(d.gamma)} |"
            row += f" {table.Gamma[family]:.5f} | {table.rank[family]} |" if k == 0 else " | |"
            lines.append(row)
    lines.append(f"\nDelta_min = {table.delta_min:.5f}, Delta_max = {table.delta_max:.5f} (Eq. 27), "
                 f"zeta = {table.zeta:g}, form = {table.form}")
    return "\n".join(lines)
