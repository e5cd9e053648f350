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
from dataclasses import fields, replace
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

import oscarm.checks as checks
from oscarm.coordinates import axis_unit
from oscarm.errors import InvalidValue, warn
from oscarm.experiment import DEFAULT_GAINS, Gains
from oscarm.records import config_value
from oscarm.runtime.simulation import BoundLoop, check_substeps
from oscarm.tuning.grey import (
    BASE_JOINT_RESPONSE,
    FORMS,
    GreyTable,
    grey_relational_grades,
    multi_response_grades,
    response_weights,
)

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
#: The grey relational grades Gamma of Tables 1 (X) and 2 (Y) as printed (Eq. 29; rank 1 for
#: the largest: Kd > Kp > Ki on both axes).
PAPER_GAMMA = {"x": {"Kp": 0.82725, "Kd": 0.85420, "Ki": 0.72134}, "y": {"Kp": 0.82483, "Kd": 0.85188, "Ki": 0.71803}}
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


def grading(responses: Sequence[str] | None, weights: Sequence[float] | None, form: str | None):
    """The responses, normalised weights and form of a grading: the RMS alone takes ``form``
    (default ``"paper"``, Tables 1-2); any other response, or several, take ``"range"`` (and
    refuse the forms of Eq. 26, which grade the RMS)."""
    responses, weights = response_weights(responses or ("rms",), weights)
    if form is None:
        form = "paper" if responses == ("rms",) else "range"
    checks.choice(form, FORMS, "form")
    if len(responses) > 1 and form != "range":
        raise InvalidValue(f"form {form!r} grades one response (Eq. 26 compares x_i with x_j); several responses "
                           f"({', '.join(responses)}) are graded in form 'range'")
    if form != "range" and responses != ("rms",):
        raise InvalidValue(f"form {form!r} grades the RMS error (Eqs. 24-26); grade {responses[0]} in form 'range'")
    return responses, weights, form


def refuse_zn(experiment, verb: str) -> None:
    """Refuse, in one line, a gain study of the Ziegler-Nichols controller, whose gains come
    from ``zn_ku``, ``zn_tu`` and ``zn_N``, not from the designs (every design would be alike)."""
    if experiment.controller == "zn":
        raise InvalidValue(f"{verb} varies the CCTC gains Kp, Kd, Ki; controller = 'zn' takes its gains from zn_ku, zn_tu "
                           "and zn_N, so every design would run alike: use controller = 'cctc' (tune --zn compares "
                           "with Ziegler-Nichols)")


def _refuse_lost_family(name: str, axis: str, stable, result, run_rows: list[int], first: int) -> None:
    """Refuse, in one line, a family none of whose designs gives a response: why its first design
    did not (unstable, or diverged when and how)."""
    if not stable[0]:
        raise InvalidValue(f"family {name!r} on {axis}: every design is unstable or diverged, the first one unstable "
                           "(Routh's condition, Eq. 22; Jury's test of the sampled loop; or RK4 at dt in continuous "
                           "mode): lower its gains")
    i = run_rows.index(first)
    raise InvalidValue(f"family {name!r} on {axis}: every design diverged, the first at t = "
                       f"{result.metrics['diverged_at'][i]:.4g} s ({result.metrics['diverged_reason'][i]})")


def check_base_responses(simulator: BoundLoop, responses: Sequence[str]) -> None:
    """Refuse, in one line and before any run, a base response this kernel's base cannot give:
    ``base_rms`` on a base of several joints, ``base_rms:<joint>`` of a joint not the base's."""
    joints = tuple(simulator.loop.base_joints)
    for r in responses:
        if r == "base_rms" and len(joints) > 1:
            raise InvalidValue(f"base_rms grades a one-joint base; this one has {len(joints)} ({', '.join(joints)}): "
                               f"grade each joint with {', '.join(BASE_JOINT_RESPONSE + j for j in joints)}")
        joint = r[len(BASE_JOINT_RESPONSE):] if r.startswith(BASE_JOINT_RESPONSE) else None
        if joint is not None and joint not in joints:
            raise InvalidValue(f"response {r!r}: {joint!r} is not a base joint ({', '.join(joints)})"
                               f"{checks.nearest(joint, joints)}")


def design_responses(simulator: BoundLoop, result, axis_index: int, responses: Sequence[str]) -> list[dict]:
    """Each design's responses (:data:`oscarm.tuning.grey.RESPONSES`) from a run's metrics.

    The swept axis's RMS error, settling time (the horizon where it never settles), overshoot
    (0 where none) and steady-state error; the base's RMS vibration (a one-joint base; one
    joint's with ``base_rms:<joint>``); the mean RMS effort of the actuators (the coordinates
    that are not passive). NaN for every response of a diverged design.
    """
    check_base_responses(simulator, responses)
    m = result.metrics
    n = m["rms"].shape[0]
    columns = {}
    for r in responses:
        if r in ("rms", "steady_state_error"):
            v = m[r][:, axis_index]
        elif r == "settling_time":
            v = np.where(np.isnan(m[r][:, axis_index]), result.experiment.horizon, m[r][:, axis_index])
        elif r == "overshoot":
            v = np.nan_to_num(m[r][:, axis_index], nan=0.0)
        elif r == "base_rms" or r.startswith(BASE_JOINT_RESPONSE):
            base, joints = np.asarray(m["base_rms"]), tuple(simulator.loop.base_joints)
            joint = r[len(BASE_JOINT_RESPONSE):] if r != "base_rms" else joints[0]
            v = base if base.ndim == 1 else base[:, joints.index(joint)]
        else:  # effort_rms, mean over the actuators
            passive = set(simulator.loop.passive_joints)
            actuated = [i for i, j in enumerate(simulator.joint_names) if j not in passive]
            v = m["effort_rms"][:, actuated].mean(axis=1)
        columns[r] = np.where(m["diverged"], np.nan, v)
    return [{r: float(columns[r][k]) for r in responses} for k in range(n)]


def sweep(axis: str = "x", *, simulator: BoundLoop, families=TABLE_FAMILIES, zeta: float = 0.5,
          form: str | None = None, responses: Sequence[str] | None = None,
          weights: Sequence[float] | None = None) -> GreyTable:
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
    zeta : float, default 0.5
        See :func:`oscarm.tuning.grey.grey_relational_grades`.
    form : {"paper", "deng", "range"}, optional
        Default ``"paper"`` for the RMS alone (Tables 1-2), ``"range"`` for several responses.
    responses : sequence of str, optional
        What is graded (:data:`oscarm.tuning.grey.RESPONSES`; default ``("rms",)``).
    weights : sequence of float, optional
        One per response (normalised; default equal).

    Returns
    -------
    GreyTable
        With each design's gains and ``diverged`` flag; designs that violate Eq. 22, or whose
        loop as simulated is unstable (Jury's test when sampled, RK4 at dt when continuous:
        :mod:`oscarm.stability`), are flagged as diverged without being simulated, and
        ``discrete_stable = False``.
    """
    responses, weights, form = grading(responses, weights, form)
    sim = simulator
    refuse_zn(sim.experiment, "sweep")
    check_substeps(sim.experiment, allow_large=None)
    check_base_responses(sim, responses)  # before any design runs
    designs = family_designs(families)
    flat = [g for gs in designs.values() for g in gs]
    gains, a = axis_gains(sim, axis, [g["Kp"] for g in flat], [g["Kd"] for g in flat], [g["Ki"] for g in flat])
    experiment = sim.loop.resolve(sim.experiment)
    moves = axis in experiment.circle_axes if experiment.reference == "circle" else experiment.step[a] != 0
    # Without a move, a disturbance or a displaced base, the axis's error is only the others' coupling
    # (with one of them, it is the rejection being graded).
    disturbed = (experiment.disturbance != "none" or np.any(experiment.initial_base_offset)
                 or np.any(experiment.initial_base_velocity))
    if not moves and not disturbed:
        warn(f"task axis {axis!r} does not move (its step is 0 {axis_unit(axis)}, or a circle leaves it) and nothing "
             "disturbs the run: its error is only what the other axes' moves couple into it, so its grades rank that "
             "residue, not its tracking; give it a step (step in an experiment file's [experiment], Experiment.step) "
             "to tune it, or leave it out (--axis)")
    # Eq. 22, and the loop as simulated (Jury's test when sampled): an unstable design is not run.
    stable = gains.routh_stable().all(axis=1) & sim.stability(gains).designs_stable
    rows = [{r: float("nan") for r in responses} for _ in flat]
    diverged = ~stable
    if stable.any():
        result = sim.run(Gains(gains.Kp[stable], gains.Kd[stable], gains.Ki[stable]), store_trajectories=False)
        for k, row in zip(np.flatnonzero(stable), design_responses(sim, result, a, responses)):
            rows[k] = row
        diverged[stable] = result.metrics["diverged"]
    values, flags, k = {}, {}, 0
    for name, gs in designs.items():
        values[name] = rows[k:k + len(gs)]
        flags[name] = list(diverged[k:k + len(gs)])
        if all(flags[name]):
            _refuse_lost_family(name, axis, stable[k:k + len(gs)], result if stable.any() else None,
                                np.flatnonzero(stable).tolist(), k)
        k += len(gs)
    if form == "range":
        table = multi_response_grades(values, responses, weights, gains=designs, zeta=zeta, diverged=flags)
    else:
        table = grey_relational_grades({f: [row["rms"] for row in v] for f, v in values.items()}, designs, zeta=zeta,
                                       form=form, diverged=flags)
    tested = iter(stable.tolist())
    table = replace(table, families={f: tuple(replace(d, discrete_stable=next(tested)) for d in ds)
                                     for f, ds in table.families.items()})
    return replace(table, provenance={"axis": axis, **run_provenance(sim)})


def run_provenance(simulator: BoundLoop) -> dict:
    """What a tuning result ran, JSON-able: the whole experiment (every field, as an experiment
    file takes it), the kernel's folder, hash, variant and model, the plant's parameters (a
    baked kernel's own values), and the versions and build of the kernel."""
    loop = simulator.loop
    experiment = simulator.experiment
    return {
        "experiment": config_value({f.name: getattr(experiment, f.name) for f in fields(experiment)}),
        "kernel": str(loop.folder), "kernel_hash": loop.hash, "variant": "parametric" if loop.parametric else "baked",
        "model": loop.manifest["model"],
        "parameters": (dict(zip(simulator.parameter_names, simulator.p_plant.tolist())) if loop.parametric
                       else dict(loop.baked_parameters)),
        "versions": dict(loop.versions), "build": dict(loop.build_record),
    }


def read_measurements(path: str | Path, responses: Sequence[str] | None = None):
    """Read a CSV of measurements: header ``family,gain,value,<response>...``, one row per design.

    Parameters
    ----------
    path : str or Path
    responses : sequence of str, optional
        The response columns to read (:data:`oscarm.tuning.grey.RESPONSES`); default the RMS
        alone, whose column may be called ``rms`` or ``x_j`` (Tables 1-2). Other columns are
        ignored.

    Returns
    -------
    (dict, dict)
        Per family in file order: with the RMS alone, its x_j values (m); else each design's
        responses by name. And the gains by family.

    Raises
    ------
    OscarmError
        For a missing file or column, a non-numeric, negative or NaN value, a zero RMS.
    """
    path = Path(path)
    names = tuple(responses) if responses else ("rms",)
    # Excel's "CSV UTF-8" starts with a byte-order mark, which read_text drops.
    text = checks.read_text(path, "measurements file")
    reader = csv.DictReader(text.splitlines())
    in_file = reader.fieldnames or []
    # x_j stays the RMS column's name of Tables 1-2.
    column = {r: ("x_j" if r == "rms" and "rms" not in in_file else r) for r in names}
    required = ["family", "gain", "value", *column.values()]
    header = ",".join(["family", "gain", "value", *(c if c != "rms" else "x_j" for c in column.values())])
    if any(c not in in_file for c in required):
        missing = [c for c in required if c not in in_file]
        raise InvalidValue(f"{path}: missing column(s) {', '.join(missing)} (header must be {header})")
    x: dict[str, list] = {}
    gains: dict[str, list[dict]] = {}
    seen: dict[tuple[str, float], int] = {}
    for line, row in enumerate(reader, start=2):
        if None in row or any(row[c] is None for c in required):
            raise InvalidValue(f"{path}:{line}: expected the {len(required)} columns {header}")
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
        measured = {}
        for r, c in column.items():
            v = checks.number(row[c], f"{path}:{line}: {c}", parse_strings=True)
            if r == "rms" and v <= 0:
                raise InvalidValue(f"{path}:{line}: {c} must be > 0 (an RMS error in metres), got {v:g}")
            if v < 0:
                raise InvalidValue(f"{path}:{line}: {c} must be >= 0 (smaller is better), got {v:g}")
            measured[r] = v
        if (family, value) in seen:
            raise InvalidValue(f"{path}:{line}: {family} = {value:g} repeats line {seen[family, value]}")
        seen[family, value] = line
        x.setdefault(family, []).append(measured["rms"] if names == ("rms",) else measured)
        gains.setdefault(family, []).append({gain: value})
    if not x:
        raise InvalidValue(f"{path}: no rows")
    return x, gains


def table_markdown(table: GreyTable, paper: Mapping[str, Sequence[float]] | None = None) -> str:
    """The table as Markdown, the paper's x_j beside ours when given (one response); in the
    range form each response's value and gamma, and the design's grade."""
    if table.form == "range":
        return _range_markdown(table)
    # x_j's unit is its axis's; a table graded from a measurements file has the file's, which it
    # does not name (metres for Tables 1-2, radians for a rotational axis' sweep).
    unit = f" [{axis_unit(table.provenance['axis'])}]" if "axis" in table.provenance else ""
    head = (f"| family | design | x_j{unit} |" + (f" paper x_j{unit} | ours - paper [%] |" if paper else "")
            + " x_i | Delta | gamma | Gamma | rank |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for family, designs in table.families.items():
        for k, d in enumerate(designs):
            gains = ", ".join(f"{g}={v:g}" for g, v in d.gains.items())
            def fmt(v, d=d):
                if v is None or (isinstance(v, float) and not math.isfinite(v)):
                    return "unstable" if d.discrete_stable is False else "diverged"
                return f"{v:.5f}"
            row = f"| {family if k == 0 else ''} | {gains} | {fmt(d.x_j)} |"
            if paper:
                diff = 100 * (d.x_j - paper[family][k]) / paper[family][k] if math.isfinite(d.x_j) else float("nan")
                row += f" {paper[family][k]:.5f} | {diff:+.1f} |"
            row += f" {fmt(d.x_i)} | {fmt(d.delta)} | {fmt(d.gamma)} |"
            row += f" {table.Gamma[family]:.5f} | {table.rank[family]} |" if k == 0 else " | |"
            lines.append(row)
    lines.append(f"\nDelta_min = {table.delta_min:.5f}, Delta_max = {table.delta_max:.5f} (Eq. 27), "
                 f"zeta = {table.zeta:g}, form = {table.form}")
    if table.form == "paper":
        lines.append("(form paper: Eq. 26 as printed, |x_i - x_j| with x_j in its unit; a design's gamma is not its "
                     "quality, and with x_j in m the best design has the least; Gamma ranks the gains. "
                     "--form deng or range grades the designs themselves)")
    return "\n".join(lines)


def _range_markdown(table: GreyTable) -> str:
    def fmt(v):
        return "-" if v is None or not math.isfinite(v) else f"{v:.5g}"

    head = ("| family | design | " + " | ".join(f"{r} | gamma {r}" for r in table.responses) + " | grade | Gamma | rank |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for family, designs in table.families.items():
        for k, d in enumerate(designs):
            gains = ", ".join(f"{g}={v:g}" for g, v in d.gains.items())
            cells = " | ".join(f"{fmt(d.responses[r]['value'])} | {fmt(d.responses[r]['gamma'])}" for r in table.responses)
            bad = "unstable" if d.discrete_stable is False else "diverged"
            row = f"| {family if k == 0 else ''} | {gains} | {cells} | {bad if d.diverged else fmt(d.grade)} |"
            row += f" {table.Gamma[family]:.5f} | {table.rank[family]} |" if k == 0 else " | |"
            lines.append(row)
    weights = ", ".join(f"{r} {w:.3g}" for r, w in zip(table.responses, table.weights))
    lines.append(f"\nrange form: Delta_min = {table.delta_min:.5f}, Delta_max = {table.delta_max:.5f}, "
                 f"zeta = {table.zeta:g}, weights {weights}")
    return "\n".join(lines)
