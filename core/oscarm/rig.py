"""The paper's experiments (Section 5.3: Figs. 10, 11, 13) simulated on an emulated rig.

The paper tunes its hardware rig and shows the results in Figs. 10 (tracking error and base
vibration against the gains, X and Y), 11 (grey PID against Ziegler-Nichols) and 13 (grey PID
with ACCTC). It describes the rig in words only. Here the rig is *emulated*: the default model
(the paper's 2R on its spring base), sampled and held, its measurements quantised, noisy and a
sample late, its actuators limited, its base pushed once, all seeded. Every one of those values
is an assumption, listed with its reason in one file, ``emulated_rig.toml`` beside this module
(:data:`RIG_FILE`), which the report prints. These are simulations labelled as such, not the
paper's measurements.

What the paper prints is used as printed: X's experimental sequence (50, 40, 30) ->
(50, 1, 30) -> (100, 1, 30) -> (100, 1, 4) (Fig. 10(a)). It prints no Y sequence and no gains
for Figs. 11 and 13: there, Y is tuned by our Fig. 7 process (:func:`oscarm.tuning.modification.
modification_process`) run on the emulated rig from the same start, X held at the printed
final gains; Fig. 11 compares those gains with Ziegler-Nichols (Eq. 31) on the rig, Fig. 13
runs them with ACCTC (Eq. 20) under the file's model error.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Mapping

import oscarm.checks as checks
from oscarm.errors import InvalidValue
from oscarm.experiment import Experiment, Gains, experiment_from_mapping
from oscarm.records import FrozenDict
from oscarm.simulation import Simulator
from oscarm.tuning.modification import FIG7, GAIN_NAMES, modification_process

#: The rig's assumptions: ``[experiment]`` (an Experiment), ``[rig]`` (gains and model error)
#: and ``[assumptions]`` (one reason per value of the other two).
RIG_FILE = Path(__file__).with_name("emulated_rig.toml")
_RIG_FIELDS = ("start", "sequence_x", "model_error")


@dataclass(frozen=True)
class EmulatedRig:
    """The emulated rig, as its file defines it.

    Attributes
    ----------
    experiment : Experiment
        Sampling, measurement realism, actuator limits and the base's push.
    start : (float, float, float)
        Kp, Kd, Ki on both axes before tuning.
    sequence_x : tuple of (float, float, float)
        The X gains run in turn (Section 5.3's printed sequence), Y held at ``start``.
    model_error : mapping of str to float
        The ACCTC controller's parameter errors of Fig. 13.
    assumptions : mapping of str to str
        Each value's reason, by field name.
    path : Path
        The file read.
    file_values : mapping of str to object
        Every value the file set when it was read, by field name (the experiment's and the
        rig's), as TOML gave them: what the report prints beside the reasons.
    """

    experiment: Experiment
    start: tuple[float, float, float]
    sequence_x: tuple[tuple[float, float, float], ...]
    model_error: Mapping[str, float]
    assumptions: Mapping[str, str]
    path: Path
    file_values: Mapping[str, object] = FrozenDict()

    def values(self) -> dict[str, object]:
        """Every value the file set when it was read, by field name (:attr:`file_values`)."""
        return dict(self.file_values)


def _triple(value, what: str) -> tuple[float, float, float]:
    if not isinstance(value, (list, tuple)) or len(value) != 3:
        raise InvalidValue(f"{what} must be [Kp, Kd, Ki] (got {value!r})")
    return tuple(checks.number(x, what) for x in value)


def load_rig(path: str | Path = RIG_FILE) -> EmulatedRig:
    """Read an emulated rig's file (default :data:`RIG_FILE`); every value needs its reason.

    Raises
    ------
    OscarmError
        One line naming what is wrong: invalid TOML, an unknown table or field, a value
        without a reason in ``[assumptions]`` or a reason for no value.
    """
    path = Path(path)
    data = checks.parse_toml(checks.read_text(path, "rig file"), str(path))
    checks.refuse_unknown(data, ("experiment", "rig", "assumptions"), "table", str(path))
    rig = data.get("rig", {})
    checks.refuse_unknown(rig, _RIG_FIELDS, "field in [rig]", str(path))
    for name in _RIG_FIELDS:
        if name not in rig:
            raise InvalidValue(f"{path}: [rig] needs {name}")
    set_here = [*data.get("experiment", {}), *_RIG_FIELDS]
    reasons = data.get("assumptions", {})
    missing = [name for name in set_here if name not in reasons]
    if missing:
        raise InvalidValue(f"{path}: {missing[0]} has no reason in [assumptions] (every value of the rig is an assumption)")
    stray = [name for name in reasons if name not in set_here]
    if stray:
        raise InvalidValue(f"{path}: [assumptions] gives a reason for {stray[0]}, which the file does not set")
    experiment = experiment_from_mapping(data.get("experiment", {}), str(path))
    errors = rig["model_error"]
    if not isinstance(errors, Mapping):
        raise InvalidValue(f"{path}: [rig] model_error must be a table of parameter factors")
    return EmulatedRig(experiment, _triple(rig["start"], f"{path}: [rig] start"),
                       tuple(_triple(g, f"{path}: [rig] sequence_x") for g in rig["sequence_x"]),
                       FrozenDict({k: checks.number(v, f"{path}: model_error.{k}") for k, v in errors.items()}),
                       FrozenDict({k: checks.string(v, f"{path}: assumptions.{k}") for k, v in reasons.items()}), path,
                       FrozenDict({**data.get("experiment", {}), **{name: rig[name] for name in _RIG_FIELDS}}))


def _gains(x: tuple[float, float, float], y: tuple[float, float, float]) -> Gains:
    return Gains.of(*([x[k], y[k]] for k in range(3)))


def run_rig(rig: EmulatedRig | None = None, *, params=None, quick: bool = False, progress=None) -> dict:
    """Run the experiments of Figs. 10, 11 and 13 on the emulated rig.

    Parameters
    ----------
    rig : EmulatedRig, optional
        Default :func:`load_rig` of :data:`RIG_FILE`.
    params : str or Path, optional
        The plant (default: the built-in model, the paper's).
    quick : bool
        A coarser Fig. 7 search (21 values per gain, as the quick report's).
    progress : callable, optional
        Called with a short message as each part starts.

    Returns
    -------
    dict
        ``"runs"``: SimulationResult per figure and label (``"fig10a"``: the printed X
        sequence; ``"fig10b"``: Y's steps of our Fig. 7 process; ``"fig11"``: grey against ZN;
        ``"fig13"``: CCTC and ACCTC with the grey gains); ``"summary"``: the same as
        :meth:`SimulationResult.summary` dicts; ``"modification"``: the Y process
        (:meth:`Modification.as_dict`); ``"final"``: the grey gains per axis; ``"rig"``.
    """
    rig = rig or load_rig()
    say = progress or (lambda message: None)
    base = rig.experiment
    sim = Simulator(base, params)
    runs: dict[str, dict[str, object]] = {"fig10a": {}, "fig10b": {}, "fig11": {}, "fig13": {}}

    def label(g):
        return f"(Kp, Kd, Ki) = ({', '.join(f'{v:g}' for v in g)})"

    say("emulated rig: Fig. 10(a), the printed X sequence")
    for g in rig.sequence_x:
        runs["fig10a"][label(g)] = sim.run(_gains(g, rig.start), allow_unstable=True)
    final_x = rig.sequence_x[-1]
    say("emulated rig: Fig. 10(b), Y tuned by our Fig. 7 process on the rig")
    plan = replace(FIG7, points=21) if quick else FIG7
    process = modification_process({"x": final_x, "y": rig.start}, ("y",), simulator=sim, gain_range=plan.gain_range,
                                   points=plan.points, warn_at_range_top=False)
    for step in process.steps:
        y = tuple(step.gains[g] for g in GAIN_NAMES)
        runs["fig10b"][f"{step.tuned or 'start'}: {label(y)}"] = sim.run(_gains(final_x, y), allow_unstable=True)
    final_y = tuple(process.final["y"][g] for g in GAIN_NAMES)
    grey = _gains(final_x, final_y)
    say("emulated rig: Fig. 11, grey PID against Ziegler-Nichols")
    runs["fig11"]["grey PID"] = sim.run(grey, allow_unstable=True)
    runs["fig11"]["Ziegler-Nichols"] = Simulator(replace(base, controller="zn"), params).run(allow_unstable=True)
    say("emulated rig: Fig. 13, grey PID with ACCTC")
    runs["fig13"]["CCTC (exact model)"] = runs["fig11"]["grey PID"]
    acctc = ", ".join(f"{k} x {v:g}" for k, v in rig.model_error.items())
    runs["fig13"][f"ACCTC ({acctc})"] = Simulator(replace(base, model_error=dict(rig.model_error)), params).run(
        grey, allow_unstable=True)
    summary = {fig: {name: r.summary() for name, r in by_label.items()} for fig, by_label in runs.items()}
    return {"runs": runs, "summary": summary, "modification": process.as_dict(), "rig": rig,
            "final": {"x": dict(zip(GAIN_NAMES, final_x)), "y": dict(zip(GAIN_NAMES, final_y))}}
