"""Studies bigger than one batch: gain grids and Monte Carlo of model error, in chunks, to Parquet.

A study is a *plan* (what design ``i`` is: its gains and, for a Monte Carlo, the factors of the
controller's model) and a chunk runner (:func:`run_chunk`: designs ``start <= i < stop`` through
the batched compiled loop, metrics only, as named columns). Design ``i`` depends on ``i`` alone,
never on the chunking: a grid numbers its designs in C order of (Kp, Kd, Ki), Ki fastest; a
Monte Carlo draws design ``i``'s factors from ``numpy.random.default_rng([seed, i])``
(:func:`oscarm.tuning.search.robustness` draws the same stream). So any split of the designs
into chunks, run in any order on any worker, gives the same rows, and a study can be resumed
chunk by chunk.

:func:`grid` and :func:`montecarlo` (the ``oscarm grid`` and ``oscarm montecarlo`` verbs) run a
plan through :func:`run_study`: chunk by chunk, on this process's cores or on Dask
(:mod:`oscarm.tuning.cluster`), each chunk written as a Parquet part by this process alone.
"""

from __future__ import annotations

import fcntl
import json
import os
import platform
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass, field, fields, replace
from importlib.metadata import version
from pathlib import Path
from typing import Mapping

import numpy as np

import oscarm.checks as checks
from oscarm.coordinates import axis_unit
from oscarm.errors import FileProblem, InvalidType, InvalidValue, file_problem
from oscarm.experiment import DEFAULT_GAINS, Gains, routh_stable
from oscarm.records import config_value, jsonable
from oscarm.runtime.output import coordinate_units
from oscarm.runtime.simulation import BoundLoop, check_substeps
from oscarm.tuning.cluster import check_not_a_child_process, check_scheduler, chunks_on_dask
from oscarm.tuning.sweeps import GAIN_FAMILIES, refuse_zn

#: The parameter kinds a Monte Carlo of model error scales.
UNCERTAIN_KINDS = ("mass", "length", "stiffness")
#: The per-axis metrics of a study's rows (m, s, 1, m).
AXIS_METRICS = ("rms", "settling_time", "overshoot", "steady_state_error")


def gain_values(lo: float, hi: float, n: int, *, log: bool = False, what: str = "gain") -> np.ndarray:
    """``n`` values from ``lo`` to ``hi`` (both included), evenly or log-evenly spaced.

    Parameters
    ----------
    lo, hi : float
        The first and last value (``lo <= hi``; ``lo = hi`` needs ``n = 1``).
    n : int
        How many, >= 1.
    log : bool, default False
        Geometric spacing (needs ``lo > 0``).
    what : str
        The gain's name, for the error message.

    Returns
    -------
    ndarray, shape (n,)
    """
    lo, hi = checks.number(lo, f"{what} LO"), checks.number(hi, f"{what} HI")
    n = checks.integer(n, f"{what} N", minimum=1)
    if hi < lo or (hi == lo and n > 1):
        raise InvalidValue(f"{what} {lo:g}:{hi:g}:{n} is {'decreasing' if hi < lo else 'empty'}: LO < HI (or LO = HI "
                           "with N = 1)")
    if log:
        if lo <= 0:
            raise InvalidValue(f"{what} {lo:g}:{hi:g}:{n}: log spacing needs LO > 0")
        return np.geomspace(lo, hi, n) if n > 1 else np.array([lo])
    return np.linspace(lo, hi, n) if n > 1 else np.array([lo])


def montecarlo_factors(seed: int, spread: float, n_scaled: int, start: int, stop: int) -> np.ndarray:
    """The factors of designs ``start .. stop - 1``: design ``i`` draws its ``n_scaled`` factors
    from U(1 - spread, 1 + spread) with ``numpy.random.default_rng([seed, i])``.

    Returns
    -------
    ndarray, shape (stop - start, n_scaled)
    """
    out = np.empty((stop - start, n_scaled))
    for k, i in enumerate(range(start, stop)):
        out[k] = np.random.default_rng([seed, i]).uniform(1 - spread, 1 + spread, n_scaled)
    return out


@dataclass(frozen=True)
class GridPlan:
    """Every (Kp, Kd, Ki) of three value lists, the same on each of ``axes``, the other task
    axes at :data:`~oscarm.experiment.DEFAULT_GAINS`; design ``i`` is the C-order index of
    (Kp, Kd, Ki), Ki fastest."""

    kp: tuple[float, ...]
    kd: tuple[float, ...]
    ki: tuple[float, ...]
    axes: tuple[str, ...]
    task_axes: tuple[str, ...]

    def __post_init__(self):
        for name in ("kp", "kd", "ki"):
            values = tuple(checks.number(x, name) for x in getattr(self, name))
            if not values:
                raise InvalidValue(f"the grid has no {name} values")
            object.__setattr__(self, name, values)
        if not self.axes or len(set(self.axes)) != len(self.axes):
            raise InvalidValue(f"a grid varies one or more distinct task axes (got {list(self.axes)})")
        for axis in self.axes:
            checks.choice(axis, self.task_axes, "axis")

    @property
    def designs(self) -> int:
        return len(self.kp) * len(self.kd) * len(self.ki)

    def gains(self, start: int, stop: int) -> Gains:
        """Designs ``start .. stop - 1``, one row each."""
        i = np.arange(start, stop)
        ip, id_, ii = np.unravel_index(i, (len(self.kp), len(self.kd), len(self.ki)))
        m = len(self.task_axes)
        G = {g: np.full((i.size, m), DEFAULT_GAINS[g]) for g in GAIN_FAMILIES}
        for axis in self.axes:
            a = self.task_axes.index(axis)
            G["Kp"][:, a], G["Kd"][:, a], G["Ki"][:, a] = (np.asarray(v)[k] for v, k in
                                                          ((self.kp, ip), (self.kd, id_), (self.ki, ii)))
        return Gains(G["Kp"], G["Kd"], G["Ki"])


@dataclass(frozen=True)
class MonteCarloPlan:
    """One gain design; design ``i``'s controller model scaled by :func:`montecarlo_factors`
    on every parameter of an :data:`UNCERTAIN_KINDS` kind (the plant exact)."""

    samples: int
    spread: float
    seed: int
    gains: Gains
    scaled: tuple[str, ...] = field(default=())

    def __post_init__(self):
        checks.integer(self.samples, "samples", minimum=1)
        spread = checks.number(self.spread, "spread")
        if not 0 < spread < 1:
            raise InvalidValue(f"spread must be in (0, 1) (got {spread:g})")
        checks.integer(self.seed, "seed", minimum=0)
        if self.gains.n != 1:
            raise InvalidValue(f"a Monte Carlo runs one gain design (got {self.gains.n})")

    @property
    def designs(self) -> int:
        return self.samples


def run_chunk(plan: GridPlan | MonteCarloPlan, simulator: BoundLoop, start: int, stop: int, *,
              nthreads: int | None = None) -> dict[str, np.ndarray]:
    """Designs ``start <= i < stop`` of ``plan`` as named columns (one row each).

    Columns: ``design``; the gains per task axis (``Kp_x``, ``Kd_x``, ``Ki_x``, ...); for a Monte
    Carlo the factor of every scaled parameter (``f_m1``, ...); every per-axis metric
    (``rms_x``, ...: m, s, 1, m), ``base_rms``, ``base_peak`` (m or rad; ``base_rms_<joint>``,
    ``base_peak_<joint>`` for a base of several joints), ``effort_rms_<joint>``
    (N or N m), ``routh_stable``, ``discrete_stable`` (the loop as simulated passes Jury's test
    when sampled, Routh's and RK4's at dt when continuous: :mod:`oscarm.stability`), ``diverged``, ``diverged_at``
    (s) and ``diverged_reason``. Metrics are NaN (and ``diverged_at`` NaN, ``diverged_reason``
    "") where either test fails (such designs are not run) or the design diverged.

    Parameters
    ----------
    plan : GridPlan or MonteCarloPlan
    simulator : BoundLoop
        The kernel, experiment and plant.
    start, stop : int
        ``0 <= start < stop <= plan.designs``.
    nthreads : int, optional
        Threads of the batch (default: all cores; a Dask worker passes its own count).

    Returns
    -------
    dict of str to ndarray, each of shape (stop - start,)
    """
    if not 0 <= start < stop <= plan.designs:
        raise InvalidValue(f"chunk {start}:{stop} is not within the study's {plan.designs} designs")
    sim, n = simulator, stop - start
    axes, joints = tuple(sim.task_axes), tuple(sim.loop.joint_names)
    columns: dict[str, np.ndarray] = {"design": np.arange(start, stop, dtype=np.int64)}
    p_ctrl = None
    if isinstance(plan, MonteCarloPlan):
        sim.loop.require_parametric("a Monte Carlo draws the controller's model per design")
        gains = Gains(*(np.repeat(getattr(plan.gains, g), n, axis=0) for g in GAIN_FAMILIES))
        names = tuple(sim.parameter_names)
        scaled = np.array([n_ in plan.scaled for n_ in names])
        draws = montecarlo_factors(plan.seed, plan.spread, int(scaled.sum()), start, stop)
        factors = np.ones((n, len(names)))
        factors[:, scaled] = draws
        p_ctrl = np.asarray(sim.p_plant)[None, :] * factors
    else:
        gains = plan.gains(start, stop)
    for g in GAIN_FAMILIES:
        for a, axis in enumerate(axes):
            columns[f"{g}_{axis}"] = getattr(gains, g)[:, a].copy()
    if p_ctrl is not None:
        for k, name in enumerate(names):
            if scaled[k]:
                columns[f"f_{name}"] = factors[:, k]
    routh = routh_stable(gains.Kp, gains.Kd, gains.Ki).all(axis=1)
    discrete = sim.stability(gains).designs_stable  # Jury's test when sampled (Routh's and RK4's at dt when continuous)
    stable = routh & discrete
    metrics = {f"{name}_{axis}": np.full(n, np.nan) for name in AXIS_METRICS for axis in axes}
    base_joints = tuple(sim.loop.base_joints)
    base_columns = {name: ([name] if len(base_joints) == 1 else [f"{name}_{j}" for j in base_joints])
                    for name in ("base_rms", "base_peak")}  # base_rms, or base_rms_<joint> for several
    metrics.update({column: np.full(n, np.nan) for names_ in base_columns.values() for column in names_})
    metrics.update({f"effort_rms_{joint}": np.full(n, np.nan) for joint in joints})
    diverged, diverged_at = np.zeros(n, bool), np.full(n, np.nan)
    reason = np.full(n, "", dtype=object)
    if stable.any():
        base = sim.with_experiment(replace(sim.experiment, model_error={})) if p_ctrl is not None else sim
        run = base.run(Gains(gains.Kp[stable], gains.Kd[stable], gains.Ki[stable]), store_trajectories=False,
                       nthreads=nthreads, **({"p_ctrl": p_ctrl[stable]} if p_ctrl is not None else {}))
        m = run.metrics
        ok = ~m["diverged"]
        rows = np.flatnonzero(stable)
        for name in AXIS_METRICS:
            for a, axis in enumerate(axes):
                metrics[f"{name}_{axis}"][rows] = np.where(ok, m[name][:, a], np.nan)
        for name, names_ in base_columns.items():
            values = np.asarray(m[name]).reshape(len(rows), -1)
            for k, column in enumerate(names_):
                metrics[column][rows] = np.where(ok, values[:, k], np.nan)
        for j, joint in enumerate(joints):
            metrics[f"effort_rms_{joint}"][rows] = np.where(ok, m["effort_rms"][:, j], np.nan)
        diverged[rows] = m["diverged"]
        diverged_at[rows] = m["diverged_at"]
        reason[rows] = np.where(m["diverged"], m["diverged_reason"], "")
    columns.update(metrics)
    columns.update({"routh_stable": routh, "discrete_stable": discrete, "diverged": diverged, "diverged_at": diverged_at,
                    "diverged_reason": reason.astype(str)})
    return columns


def concatenate(chunks: list[Mapping[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Chunks' columns joined in design order."""
    chunks = sorted(chunks, key=lambda c: int(c["design"][0]))
    return {name: np.concatenate([c[name] for c in chunks]) for name in chunks[0]}


#: The study's description beside its parts.
STUDY_FILE = "_study.json"
#: The gains' units (columns ``Kp_<axis>``, ...); every column's: :func:`column_units`.
GAIN_UNITS = {"Kp": "1/s^2", "Kd": "1/s", "Ki": "1/s^3"}


def column_units(loop, scaled: tuple[str, ...] = ()) -> dict[str, str]:
    """The unit of every column a study of ``loop`` (a ClosedLoop) writes that has one, by
    column name: ``rms_rx`` in rad, ``rms_x`` in m, ``base_rms_pitch`` in rad, ``effort_rms_x_b``
    in N, ``Kp_x`` in 1/s^2, a Monte Carlo's factor ``f_<parameter>`` of each ``scaled``
    parameter in 1, ... (Parquet's ``oscarm`` metadata)."""
    units = {"diverged_at": "s", **{f"f_{name}": "1" for name in scaled}}
    for axis in loop.task_axes:
        units.update({f"{g}_{axis}": GAIN_UNITS[g] for g in GAIN_FAMILIES})
        units.update({f"rms_{axis}": axis_unit(axis), f"settling_time_{axis}": "s", f"overshoot_{axis}": "1",
                      f"steady_state_error_{axis}": axis_unit(axis)})

    # (position, velocity, effort) unit of each coordinate, by its joint's kind.
    joint_units = dict(zip(loop.joint_names, coordinate_units(loop.joint_types)))
    bases = tuple(loop.base_joints)
    for name in ("base_rms", "base_peak"):
        if len(bases) == 1:
            units[name] = joint_units[bases[0]][0]
        else:
            units.update({f"{name}_{joint}": joint_units[joint][0] for joint in bases})
    units.update({f"effort_rms_{joint}": joint_units[joint][2] for joint in loop.joint_names})
    return units


def part_name(start: int) -> str:
    """The file of the chunk whose first design is ``start``."""
    return f"part-{start:012d}.parquet"


@dataclass(frozen=True)
class StudyResult:
    """A study written to ``out``: a Parquet dataset of one row per design.

    Attributes
    ----------
    out : str
        The folder (``part-<first design>.parquet`` files and ``_study.json``).
    designs, chunks, diverged : int
        Rows, parts, and the rows that diverged.
    best : mapping or None
        A grid's design of least mean RMS over its axes: its ``design``, gains, ``rms`` and
        ``rms_unit`` (m, rad, or "m and rad mixed" for a grid over position and rotational axes,
        whose mean weighs a metre like a radian).
    seconds : float
        Wall time of this run (the chunks it computed).
    provenance : mapping
        The study's inputs and the kernel's, as ``_study.json`` records them.
    """

    out: str
    designs: int
    chunks: int
    diverged: int
    best: Mapping | None
    seconds: float
    provenance: Mapping

    def table(self, columns=None):
        """Every part, in design order, as one ``pyarrow.Table`` (``columns``: only those)."""
        return read_study(self.out, columns)

    def as_dict(self) -> dict:
        """JSON-able: out, designs, chunks, diverged, best, seconds, provenance."""
        return jsonable({"out": self.out, "designs": self.designs, "chunks": self.chunks, "diverged": self.diverged,
                         "best": self.best, "seconds": self.seconds, "provenance": self.provenance})


def read_study(out, columns=None):
    """The parts of the study in ``out`` (only ``part-*.parquet``: other files in the folder are
    not the study's), in design order, as one ``pyarrow.Table``.

    Parameters
    ----------
    out : str or Path
        The study folder.
    columns : sequence of str, optional
        Only these columns.

    Returns
    -------
    pyarrow.Table
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    parts = sorted(Path(out).glob("part-*.parquet"))
    if not parts:
        raise InvalidValue(f"study folder {out} has no parts")
    return pa.concat_tables([pq.read_table(p, columns=columns) for p in parts])


def _write_part(folder, start: int, columns: Mapping[str, np.ndarray], metadata: Mapping) -> None:
    """One chunk's rows as ``part-<start>.parquet``, written under a temporary name and renamed."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    arrays = {}
    for name, values in columns.items():
        if name == "diverged_reason":
            arrays[name] = pa.array([v or None for v in values.tolist()], type=pa.string())
        elif values.dtype.kind == "f":
            arrays[name] = pa.array(values, mask=np.isnan(values))  # NaN is null: no value, not a number
        else:
            arrays[name] = pa.array(values)
    table = pa.table(arrays).replace_schema_metadata({"oscarm": json.dumps(metadata, sort_keys=True)})
    final = folder / part_name(start)
    tmp = folder / f".{final.name}.{os.getpid()}.tmp"
    try:
        # Dictionary encoding only where values repeat (the reason): on the float columns it
        # tripled the writing time, which bounds a study's rate at its one writer (README).
        pq.write_table(table, tmp, compression="zstd", use_dictionary=["diverged_reason"])
        os.replace(tmp, final)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise file_problem(exc, f"writing {final}") from None


#: The lock a study's run holds on its folder (one run at a time writes a study).
LOCK_FILE = ".study.lock"


@contextmanager
def _study_lock(out: Path):
    """Hold ``out/.study.lock`` (made with the folder if missing) for a run, without waiting: a
    second run on the same folder (a --resume while the first still writes) is refused."""
    if out.exists() and not out.is_dir():
        raise FileProblem(f"study folder {out}: a file is in the way")
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd = os.open(out / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o666)
    except OSError as exc:
        raise file_problem(exc, f"study folder {out}") from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise FileProblem(f"study folder {out} is being written by another run (it holds {LOCK_FILE}): wait for "
                              "it to end, or use another folder") from None
        yield
    finally:
        os.close(fd)


def _prepare_folder(out: Path, record: Mapping, resume: bool, force: bool) -> None:
    """The (locked) output folder, ready: used as it is if empty; a non-empty one only with
    ``resume`` (the same study, from the same kernel) or ``force`` (which removes the study's own
    files, nothing else)."""
    entries = [p for p in out.iterdir() if p.name != LOCK_FILE]
    ours = [p for p in entries if p.name == STUDY_FILE or p.name.startswith("part-")
            or (p.name.startswith(".") and p.name.endswith(".tmp"))]
    if not entries:
        return
    if force:
        for p in ours:
            p.unlink()
    elif resume:
        try:
            recorded = json.loads((out / STUDY_FILE).read_text())
        except (OSError, ValueError):
            raise InvalidValue(f"study folder {out} has no readable {STUDY_FILE}: not a study to resume") from None
        if recorded.get("study") != record["study"]:
            raise InvalidValue(f"study folder {out} holds another study ({STUDY_FILE} differs: "
                               f"{_first_difference(recorded.get('study'), record['study'])}): --resume "
                               "(resume=True) continues the same one; use another folder or --force (force=True)")
        before = recorded.get("provenance", {})
        if before.get("kernel") != record["provenance"]["kernel"]:
            raise InvalidValue(f"study folder {out} was computed by kernel {before.get('kernel')}, this run's is "
                               f"{record['provenance']['kernel']} (another oscarm, compiler or OSCARM_MARCH): its rows "
                               "would mix two builds; use another folder or --force (force=True)")
        for p in out.glob(".*.tmp"):  # a killed run's (no run holds the folder: we have its lock)
            p.unlink()
    else:
        raise InvalidValue(f"study folder {out} is not empty: --resume (resume=True) to complete the study in it, "
                           "--force (force=True) to replace it")


def _first_difference(before, now, path: str = "") -> str:
    """The first entry where two JSON records differ, as ``key = old, here new``."""
    if isinstance(before, Mapping) and isinstance(now, Mapping):
        for key in [*before, *(k for k in now if k not in before)]:
            if before.get(key) != now.get(key):
                return _first_difference(before.get(key), now.get(key), f"{path}.{key}" if path else str(key))
    return f"{path or 'the record'} = {json.dumps(before)} there, {json.dumps(now)} here"


def _write_record(out: Path, record: Mapping) -> None:
    """``_study.json``, written under a temporary name and renamed (a killed run leaves the old one
    or the new one, whole)."""
    final, tmp = out / STUDY_FILE, out / f".{STUDY_FILE}.{os.getpid()}.tmp"
    try:
        tmp.write_text(json.dumps(record, indent=2, sort_keys=True))
        os.replace(tmp, final)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise file_problem(exc, f"writing {final}") from None


def run_study(plan: GridPlan | MonteCarloPlan, *, simulator: BoundLoop, out, study: Mapping, chunk: int = 10000,
              resume: bool = False, force: bool = False, progress: bool = False,
              workers: int | None = None, scheduler: str | None = None, timeout: float = 10.0) -> StudyResult:
    """Run ``plan`` chunk by chunk, each chunk one batch, each written as a part as soon as it is
    done (memory holds a few chunks whatever the study's size): on this machine's cores, on a
    Dask ``LocalCluster`` of ``workers`` single-threaded processes, or on the cluster of
    ``scheduler`` (the same rows, bit for bit, where the workers' build key is this machine's).

    Parameters
    ----------
    plan : GridPlan or MonteCarloPlan
    simulator : BoundLoop
    out : str or Path
        The study folder.
    study : mapping
        The study's inputs (JSON-able), recorded in ``_study.json``; ``resume`` compares them.
    chunk : int, default 10000
        Designs per part.
    resume, force : bool
        Complete the parts missing from ``out``; or replace the study in it.
    progress : bool
        A progress bar over chunks on stderr.
    workers : int, optional
        Dask worker processes (one thread each) of a new ``LocalCluster``; None (and no
        ``scheduler``): this process, OpenMP on all cores.
    scheduler : str, optional
        ``tcp://HOST:PORT`` of a running Dask scheduler (``dask scheduler``, ``dask worker``);
        its workers build the kernel from the sources this process sends
        (:mod:`oscarm.tuning.cluster`). Not with ``workers``.
    timeout : float, default 10
        Seconds to reach ``scheduler``.

    Returns
    -------
    StudyResult
    """
    chunk = checks.integer(chunk, "chunk", minimum=1)
    check_substeps(simulator.experiment, allow_large=None)  # before the folder, a kernel build, or a cluster
    if workers is not None and scheduler is not None:
        raise InvalidValue("--workers and --scheduler are alternatives: give one")
    if workers is not None:
        workers = checks.integer(workers, "workers", minimum=1, maximum=checks.max_threads())
        check_not_a_child_process("workers=")  # before the folder's lock, which the parent run holds
    if scheduler is not None:
        scheduler = check_scheduler(scheduler)
        timeout = checks.number(timeout, "timeout")
        if timeout <= 0:
            raise InvalidValue(f"timeout must be > 0 s (got {timeout:g})")
    for flag, value in (("resume", resume), ("force", force), ("progress", progress)):
        checks.boolean(value, flag)
    if resume and force:
        raise InvalidValue("--resume and --force (resume=True, force=True) are alternatives: give one")
    study = {**study, "chunk": chunk}  # the parts' boundaries: a resume with another chunk would overlap them
    inputs = simulator.loop.manifest["inputs"]
    provenance = {"oscarm": version("oscarm"), "kernel": simulator.loop.hash, "model": simulator.loop.manifest["model"],
                  "casadi": inputs.get("casadi_version"), "pinocchio": inputs.get("pinocchio_version"),
                  "numpy": np.__version__, "python": platform.python_version(), "build": simulator.loop.build_record,
                  "chunk": chunk}
    record = {"study": json.loads(json.dumps(study, sort_keys=True, default=str)), "provenance": provenance}
    out = Path(out)
    with _study_lock(out):
        _prepare_folder(out, record, resume, force)
        _write_record(out, record)
        return _run_chunks(plan, simulator, out, record, chunk, progress, workers, scheduler, timeout)


def _run_chunks(plan, simulator: BoundLoop, out: Path, record: Mapping, chunk: int, progress: bool,
                workers: int | None, scheduler: str | None, timeout: float) -> StudyResult:
    """The missing parts of a prepared, locked study folder, then the study's summary."""
    metadata = {"units": column_units(simulator.loop, getattr(plan, "scaled", ())),
                "provenance": {**record["provenance"], "study": record["study"]}}
    starts = list(range(0, plan.designs, chunk))
    todo = [s for s in starts if not (out / part_name(s)).is_file()]
    started = time.perf_counter()
    bar = None
    if not todo:
        done = iter(())  # a finished study: no cluster to start
    elif workers is not None or scheduler is not None:
        done = chunks_on_dask(run_chunk, plan, simulator, todo, chunk, workers, scheduler, timeout)
    else:
        done = ((start, run_chunk(plan, simulator, start, min(start + chunk, plan.designs))) for start in todo)
    summary, computed = _Summary(plan), set()
    try:
        for start, columns in done:
            _write_part(out, start, columns, metadata)  # only the client writes
            summary.add(columns)
            computed.add(start)
            if progress and bar is None:  # from the first chunk on: a refusal before it prints one line alone
                from tqdm import tqdm

                bar = tqdm(total=len(todo), unit="chunk", file=sys.stderr)
            if bar:
                bar.update(1)
    finally:
        if bar:
            bar.close()
        # Now, not at garbage collection: a failed write or an interrupt leaves the Dask cluster,
        # and the SIGINT handler the chunks are awaited under, to the generator's own cleanup.
        getattr(done, "close", lambda: None)()
    for start in starts:  # the parts of earlier runs (--resume): one at a time
        if start not in computed:
            summary.add(_read_part(out / part_name(start), summary.columns()))
    return StudyResult(str(out), summary.rows, len(starts), summary.diverged, summary.best(),
                       round(time.perf_counter() - started, 3), record["provenance"])


class _Summary:
    """A study's row count, diverged rows and (a grid's) best design, gathered part by part, so the
    client never holds more than one part for it whatever the study's size."""

    def __init__(self, plan):
        self.plan, self.rows, self.diverged, self._best = plan, 0, 0, None

    def columns(self) -> list[str]:
        """The columns :meth:`add` reads."""
        axes = self.plan.axes if isinstance(self.plan, GridPlan) else ()
        return ["design", "diverged", *(f"rms_{a}" for a in axes), *(f"{g}_{axes[0]}" for g in GAIN_FAMILIES if axes)]

    def add(self, columns: Mapping[str, np.ndarray]) -> None:
        self.rows += len(columns["design"])
        self.diverged += int(np.count_nonzero(columns["diverged"]))
        if not isinstance(self.plan, GridPlan):
            return
        # Mean RMS over the grid's axes; NaN (not a candidate) where an axis has none: unstable or diverged.
        score = np.column_stack([np.asarray(columns[f"rms_{a}"], dtype=float) for a in self.plan.axes]).mean(axis=1)
        if np.isfinite(score).any():
            k = int(np.nanargmin(score))
            candidate = (float(score[k]), int(columns["design"][k]))  # ties: the first design, as in one pass
            if self._best is None or candidate < self._best[:2]:
                a0 = self.plan.axes[0]
                self._best = (*candidate, {g: float(columns[f"{g}_{a0}"][k]) for g in GAIN_FAMILIES})

    def best(self) -> dict | None:
        if self._best is None:
            return None
        rms, design, gains = self._best
        units = sorted({axis_unit(a) for a in self.plan.axes})
        return {"design": design, **gains, "rms": rms, "rms_unit": " and ".join(units) + (" mixed" if len(units) > 1 else "")}


def _read_part(path: Path, columns: list[str]) -> dict[str, np.ndarray]:
    """One part's ``columns`` as arrays (null floats as NaN)."""
    import pyarrow.parquet as pq

    table = pq.read_table(path, columns=columns)
    return {name: table[name].to_numpy(zero_copy_only=False) for name in columns}


def _simulator(simulator) -> BoundLoop:
    if not isinstance(simulator, BoundLoop):
        raise InvalidType(f"simulator is a Simulator or a BoundLoop (got {type(simulator).__name__})")
    return simulator


def _study_record(kind: str, simulator: BoundLoop, **inputs) -> dict:
    """What ``_study.json`` records of a study's inputs: its kind and plan, the experiment and the
    plant's parameters (``--resume`` continues only a study whose record is the same)."""
    experiment = {f.name: getattr(simulator.experiment, f.name) for f in fields(simulator.experiment)}
    return config_value({"kind": kind, **inputs, "experiment": experiment,
                         "parameters": dict(zip(simulator.parameter_names, simulator.p_plant))})


def grid(kp, kd, ki, *, simulator: BoundLoop, axes="all", out, workers: int | None = None, scheduler: str | None = None,
         chunk: int = 10000, resume: bool = False, force: bool = False, progress: bool = False,
         timeout: float = 10.0) -> StudyResult:
    """Every (Kp, Kd, Ki) of three value lists on ``axes``, written to ``out`` as a Parquet dataset.

    The same gains on each of ``axes``, the other task axes at (40, 10, 0); design ``i`` is the
    C-order index of (Kp, Kd, Ki), Ki fastest (:class:`GridPlan`). Every design has a row; those
    that violate the Routh condition of Eq. 22, or whose loop as simulated is unstable (Jury's
    test when sampled, RK4 at dt when continuous), are not run (``routh_stable`` or
    ``discrete_stable`` false, metrics null).
    ``oscarm grid`` is this function.

    Parameters
    ----------
    kp, kd, ki : sequence of float
        The values of each gain (1/s^2, 1/s, 1/s^3); :func:`gain_values` spaces them.
    simulator : BoundLoop
        The kernel, experiment and plant (:class:`oscarm.simulation.Simulator`).
    axes : str or sequence of str, default "all"
        The task axes whose gains vary.
    out : str or Path
        The study folder: ``part-<first design:012d>.parquet`` files and ``_study.json``.
    workers : int, optional
        Run on a new Dask ``LocalCluster`` of this many single-threaded worker processes.
    scheduler : str, optional
        Run on the Dask cluster of the scheduler at ``tcp://HOST:PORT`` (no shared filesystem
        needed). Neither: this process, OpenMP on every core.
    chunk : int, default 10000
        Designs per part (and per task on a cluster).
    resume, force : bool, default False
        Compute only the parts missing from ``out`` (the same study); or replace the study in it.
    progress : bool, default False
        A progress bar over chunks on stderr.
    timeout : float, default 10
        Seconds to reach ``scheduler``.

    Returns
    -------
    StudyResult
        With ``best``: the design of least mean RMS over ``axes``.
    """
    task_axes = tuple(_simulator(simulator).task_axes)
    refuse_zn(simulator.experiment, "grid")
    if isinstance(axes, str):
        axes = task_axes if axes == "all" else tuple(a.strip() for a in axes.split(","))
    values = {}
    for name, given in (("kp", kp), ("kd", kd), ("ki", ki)):
        if isinstance(given, (str, bytes)) or not hasattr(given, "__len__") or np.ndim(given) != 1:
            raise InvalidValue(f"{name} is a sequence of values (got {type(given).__name__}); gain_values spaces them")
        values[name] = tuple(checks.number(v, name) for v in given)
    plan = GridPlan(values["kp"], values["kd"], values["ki"], tuple(axes), task_axes)
    record = _study_record("grid", simulator, **values, axes=list(plan.axes))
    return run_study(plan, simulator=simulator, out=out, study=record, chunk=chunk, resume=resume, force=force,
                     progress=progress, workers=workers, scheduler=scheduler, timeout=timeout)


def montecarlo(samples: int, spread: float, seed: int, *, simulator: BoundLoop, gains: Gains | None = None, out,
               workers: int | None = None, scheduler: str | None = None, chunk: int = 10000, resume: bool = False,
               force: bool = False, progress: bool = False, timeout: float = 10.0) -> StudyResult:
    """A Monte Carlo of model error: ``samples`` controller models, one gain design, to ``out``.

    Design ``i`` scales every mass, length and stiffness of the controller's model
    (:data:`UNCERTAIN_KINDS`) by a factor from U(1 - spread, 1 + spread), drawn with
    ``numpy.random.default_rng([seed, i])``; the plant is exact. A row never depends on the
    chunking or the worker. :func:`oscarm.tuning.search.robustness` draws the same stream.
    ``oscarm montecarlo`` is this function.

    Parameters
    ----------
    samples : int
        Designs, >= 1.
    spread : float
        Half-width of the factors' range, in (0, 1).
    seed : int
        >= 0.
    simulator : BoundLoop
        A parametric kernel (a baked one has the controller's model compiled in: refused).
    gains : Gains, optional
        One design (default: (40, 10, 0) on every axis).
    out, workers, scheduler, chunk, resume, force, progress, timeout
        As for :func:`grid`.

    Returns
    -------
    StudyResult
    """
    _simulator(simulator).loop.require_parametric("montecarlo draws the controller's model per design")
    m = len(simulator.task_axes)
    gains = Gains.default(m) if gains is None else gains
    if not isinstance(gains, Gains):
        raise InvalidValue(f"gains is a Gains (got {type(gains).__name__})")
    if gains.m != m:
        raise InvalidValue(f"gains has {gains.m} values per gain, the model {m} task axes ({', '.join(simulator.task_axes)})")
    scaled = tuple(n for n in simulator.parameter_names if simulator.parameter_kinds[n] in UNCERTAIN_KINDS)
    plan = MonteCarloPlan(samples, spread, seed, gains, scaled)
    record = _study_record("montecarlo", simulator, samples=plan.samples, spread=float(plan.spread), seed=plan.seed,
                           gains={g: getattr(gains, g)[0].tolist() for g in GAIN_FAMILIES}, scaled=list(scaled))
    return run_study(plan, simulator=simulator, out=out, study=record, chunk=chunk, resume=resume, force=force,
                     progress=progress, workers=workers, scheduler=scheduler, timeout=timeout)


__all__ = ["AXIS_METRICS", "STUDY_FILE", "UNCERTAIN_KINDS", "GAIN_UNITS", "GridPlan", "MonteCarloPlan", "StudyResult",
           "concatenate", "gain_values", "grid", "montecarlo", "montecarlo_factors", "part_name", "read_study",
           "run_chunk", "run_study"]
