"""The ``oscarm`` command line: one verb per stage of the data path.

Errors are printed as one line, ``oscarm: error: <message>``, with exit status 2.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import warnings
from typing import Sequence

# The compiled kernels bring their own threads (OpenMP). Threads that busy-wait between calls
# take cores from the next batch: OpenBLAS's after every numpy call (a third of the two cores
# here; numpy only multiplies small matrices in oscarm, so it runs single-threaded), and
# OpenMP's own after a region (up to 15 % of a 2-thread batch that followed a 1-thread one;
# the kernel's regions last milliseconds, so sleeping workers cost nothing). Set before numpy
# and the kernels are first loaded; explicit settings win.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_WAIT_POLICY", "passive")

import numpy as np  # noqa: E402

import oscarm.checks as checks  # noqa: E402
from oscarm.coordinates import ROTATION_AXES, axis_unit
from oscarm.errors import InternalError, InvalidValue, OscarmError, OscarmWarning

#: Options that take a comma-separated vector, which may start with '-' (``--q -0.5,1,0``).
VECTOR_OPTIONS = ("--q", "--v", "--kp", "--kd", "--ki", "--step", "--start")


def _join_vector_options(argv: Sequence[str]) -> list[str]:
    """Turn ``--q -0.5,1,0`` into ``--q=-0.5,1,0`` so argparse does not read it as an option."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        arg = argv[i]
        if arg in VECTOR_OPTIONS and i + 1 < len(argv):
            out.append(f"{arg}={argv[i + 1]}")
            i += 2
        else:
            out.append(arg)
            i += 1
    return out


def _vector(text: str, name: str) -> np.ndarray:
    try:
        values = [float(x) for x in text.split(",") if x.strip() != ""]
    except ValueError:
        raise InvalidValue(f"--{name} expects comma-separated numbers (got {text!r})") from None
    array = np.array(values)
    if not np.all(np.isfinite(array)):
        raise InvalidValue(f"--{name} has non-finite entries ({text!r})")
    return array


def _parameter_set(args):
    """The parameter set of --params/--set, with the model swapped by --urdf/--base-joint/--tip-frame."""
    from dataclasses import replace
    from pathlib import Path

    from oscarm.urdf import load_parameters
    from oscarm.urdf.params import parse_assignments

    pset = load_parameters(args.params, parse_assignments(args.set))
    changes = {}
    if getattr(args, "urdf", None):
        path = Path(args.urdf).resolve()
        if not path.is_file():
            raise InvalidValue(f"cannot read URDF/xacro file {args.urdf}")
        changes["xacro"] = path
        # The file's stem names the generated folder: kept to the model-name characters.
        stem = re.sub(r"[^A-Za-z0-9_.-]", "_", path.name.split(".")[0])
        changes["name"] = stem if stem[:1] not in ("", ".", "-") else f"_{stem}"
    if getattr(args, "tip_frame", None):
        changes["tip_frame"] = args.tip_frame
    pset = replace(pset, **changes) if changes else pset
    if getattr(args, "base_joint", None):
        pset = pset.with_base_joints(name.strip() for name in args.base_joint.split(","))
    return pset


def _description(args):
    from oscarm.urdf import load_description

    return load_description(_parameter_set(args))


def cmd_generate(args) -> int:
    from oscarm.generation import generate, generate_closed_loop

    description = _description(args)
    if args.closed_loop:
        experiment, _ = _experiment(args, description)
        # The variant simulate builds (the same folder), unless --parametric insists.
        result = generate_closed_loop(description, experiment, variant="parametric" if args.parametric else "auto",
                                      reference_path=args.reference_path, force=args.force)
    else:
        if args.reference_path:
            raise InvalidValue("--reference-path is a closed-loop kernel's: add --closed-loop")
        given = [f"--{flag.replace('_', '-')}" for flag in (*EXPERIMENT_FLAGS, "config", "model_error", "step", "circle_axes")
                 if getattr(args, flag, None) is not None] + [f"--{flag.replace('_', '-')}" for flag in
                                                               ("delay", "passive_base", "excitation_feedforward")
                                                               if getattr(args, flag, False)]
        if given:
            raise InvalidValue(f"{given[0]} is an experiment option: add --closed-loop to generate that experiment's kernel")
        result = generate(description, parametric=args.parametric, force=args.force)
    if args.json:
        print(json.dumps({"folder": str(result.folder), "hash": result.hash, "cache_hit": result.cache_hit}))
    elif not args.quiet:
        print(result.folder)
        print(f"hash {result.hash}")
        print("cache hit" if result.cache_hit else "built")
    return 0


def cmd_eval(args) -> int:
    from oscarm.generation import generate
    from oscarm.runtime import load

    description = _description(args)
    nq = description.nq
    q = _vector(args.q, "q")
    v = _vector(args.v, "v") if args.v is not None else np.zeros(nq)
    for name, x in (("q", q), ("v", v)):
        if x.shape != (nq,):
            raise InvalidValue(
                f"--{name} needs {nq} values ({', '.join(description.joint_names)}), got {x.size}"
            )
    model = load(generate(description))
    terms = model.terms(q, v)
    result = {
        "joint_names": list(model.joint_names),
        "q": q.tolist(),
        "v": v.tolist(),
        "M": terms["M"].tolist(),
        "nle": terms["nle"].tolist(),
        "g": terms["g"].tolist(),
        "C": terms["C"].tolist(),
        "K": model.K().tolist(),
        "D": model.D().tolist(),
        "J": terms["J"].tolist(),
        "Jdot": terms["Jdot"].tolist(),
        "tip": terms["tip"].tolist(),
        "tip_placement": model.tip_placement(q).tolist(),
    }
    if args.json:
        print(json.dumps(result))
        return 0
    if args.quiet:
        return 0
    np.set_printoptions(precision=6, suppress=True, linewidth=100)
    axes = ", ".join(description.params.task_axes)
    positions = ", ".join(a for a in description.params.task_axes if a not in ROTATION_AXES)
    print(f"model {model.manifest['model']} ({model.folder.name})")
    print(f"coordinates (model order): {', '.join(model.joint_names)}")
    print(f"q = {q}  [m, rad]\nv = {v}  [m/s, rad/s]")
    for key, label in (
        ("M", "M(q), inertia [kg, kg m, kg m^2]"),
        ("nle", "nle(q, v) = C(q, v) v + g(q), the paper's C vector [N, N m]"),
        ("g", "g(q), gravity [N, N m]"),
        ("C", "C(q, v), Coriolis matrix"),
        ("K", "K, stiffness [N/m]"),
        ("D", "D, damping [N s/m]"),
        ("J", f"J(q), task Jacobian, rows {axes}"),
        ("Jdot", f"Jdot(q, v), rows {axes}"),
        ("tip", f"tip(q) = H, the tip's position along the position task axes ({positions}) [m]"),
    ):
        print(f"{label}:\n{np.array(result[key])}")
    return 0


def _vector_option(text, name, m):
    values = _vector(text, name)
    if values.size == 1:
        values = np.repeat(values, m)
    if values.size != m:
        raise InvalidValue(f"--{name} needs {m} values (one per task axis), got {values.size}")
    return values


#: Experiment fields settable by flag: flag name -> (field, type).
EXPERIMENT_FLAGS = {
    "horizon": ("horizon", float), "T": ("T", float), "dt": ("dt", float), "mode": ("mode", str),
    "reference": ("reference", str), "disturbance": ("disturbance", "disturbance"), "controller": ("controller", str),
    "pseudo_inverse": ("pseudo_inverse", str), "null_space_gain": ("null_space_gain", float),
    "base_damping_gain": ("base_damping_gain", float),
    "estimate": ("estimate", str), "initial_base_offset": ("initial_base_offset", "per_base"),
    "initial_base_velocity": ("initial_base_velocity", "per_base"),
    "torque_limit": ("torque_limit", "limits"), "noise_std": ("noise_std", float), "noise_seed": ("noise_seed", int),
    "quantization": ("quantization", float), "kernel": ("kernel", str),
}


def _experiment(args, description):
    """The Experiment of ``--config`` and the experiment flags (flags win), and the config's [gains]."""
    from oscarm.experiment import disturbance_fields, experiment_from_mapping, load_experiment, parse_model_error

    fields: dict = {}
    gains_table: dict = {}
    if args.config:
        experiment, gains_table = load_experiment(args.config)
        fields = fields_of(experiment)
    m = len(description.task_rows)
    for flag, (name, kind) in EXPERIMENT_FLAGS.items():
        value = getattr(args, flag)
        if value is not None:
            if kind == "limits":  # N | N1,...,Nk | urdf
                value = value.strip()
                if value != "urdf":
                    try:  # inf is allowed: an actuator without a limit
                        values = [float(x) for x in value.split(",")]
                    except ValueError:
                        raise InvalidValue(f"--torque-limit expects N, N1,...,Nk (one per actuator) or urdf "
                                          f"(got {value!r})") from None
                    value = tuple(values) if len(values) > 1 else values[0]
            elif kind == "per_base":  # X (the excited base joint) or X1,X2,... (one per base joint)
                try:
                    values = [float(x) for x in value.split(",")]
                except ValueError:
                    raise InvalidValue(f"--{flag.replace('_', '-')} expects a number, or one per base joint "
                                       f"(got {value!r})") from None
                value = tuple(values) if len(values) > 1 else values[0]
            elif kind == "disturbance":
                fields.update(disturbance_fields(value))
                continue
            elif kind in (float, int):
                try:
                    value = kind(value)
                except ValueError:
                    what = "an integer" if kind is int else "a number"
                    raise InvalidValue(f"--{flag.replace('_', '-')} expects {what} (got {value!r})") from None
            fields[name] = value
    for flag in ("delay", "passive_base", "excitation_feedforward"):
        if getattr(args, flag, False):
            fields[flag] = True
    if args.T is not None and args.dt is None:
        fields["dt"] = fields["T"]
    if args.step is not None:
        fields["step"] = tuple(_vector_option(args.step, "step", m))
    if args.circle_axes is not None:
        fields["circle_axes"] = tuple(a.strip() for a in args.circle_axes.split(","))
    if args.model_error is not None:
        kinds = {n: p.kind for n, p in description.params.parameters.items()}
        fields["model_error"] = parse_model_error(args.model_error, description.params.names, kinds)
    q0 = _start_pose_option(args)
    if q0:
        fields["initial_joints"] = {**fields.get("initial_joints", {}), **q0}
    return experiment_from_mapping(fields, args.verb), gains_table


def _start_pose_option(args) -> dict[str, float]:
    """``--q0 NAME=VALUE,...`` as a dict (empty without the flag)."""
    text = getattr(args, "q0", None)
    if text is None:
        return {}
    out = {}
    for item in text.split(","):
        name, sep, value = item.partition("=")
        try:
            if not sep or not name.strip():
                raise ValueError
            number = float(value)
        except ValueError:
            raise InvalidValue(f"--q0 expects NAME=VALUE[,NAME=VALUE...] in rad or m (got {item!r})") from None
        if name.strip() in out:
            raise InvalidValue(f"--q0 names {name.strip()!r} twice: give each joint once")
        out[name.strip()] = number
        if not np.isfinite(out[name.strip()]):
            raise InvalidValue(f"--q0 {name.strip()} must be finite (got {value!r})")
    return out


def _experiment_of_config(args, description):
    """The Experiment of ``--config`` and the experiment flags, as simulate's (sweep, tune), with
    at most 64 sub-steps a sample: checked before any kernel is built (they take no --allow-large)."""
    from oscarm.runtime.simulation import check_substeps

    experiment, _ = _experiment(args, description)
    check_substeps(experiment, allow_large=None)
    return experiment


def _paper_run(experiment, description) -> bool:
    """Whether a run is the paper's own (the built-in model with its values, the default
    experiment), so that the paper's printed numbers may stand beside ours."""
    from oscarm.experiment import Experiment
    from oscarm.urdf import DEFAULT_PARAMS, load_parameters

    params = description.params
    return (experiment == Experiment() and params.path == DEFAULT_PARAMS.resolve()
            and params.values() == load_parameters(DEFAULT_PARAMS).values())


def _q0_source(args, experiment, source: str) -> str:
    """Where the start pose came from, as the CLI reports it: flag, config, params or auto."""
    if source != "experiment":
        return source
    return "flag" if getattr(args, "q0", None) is not None else "config"


def cmd_simulate(args) -> int:
    from oscarm.experiment import DEFAULT_GAINS, Gains
    from oscarm.runtime.output import plot_response, trajectory_table, write_csv, write_json, write_outputs
    from oscarm.simulation import Simulator

    if args.animate and not args.out:
        raise InvalidValue("--animate needs --out DIR (the GIF is written there)")
    description = _description(args)
    m = len(description.task_rows)
    experiment, gains_table = _experiment(args, description)

    def gain(flag, key, default):
        text = getattr(args, flag)
        if text is not None:
            return _vector_option(text, flag, m)
        if key in gains_table:
            values = np.atleast_1d(np.asarray(gains_table[key], dtype=float))
            if values.shape not in ((1,), (m,)):
                raise InvalidValue(f"{args.config}: gains.{key} needs 1 or {m} values (one per task axis), got {values.size}")
            return np.broadcast_to(values, (m,))
        return np.full(m, default)

    if experiment.controller == "zn" and any(getattr(args, g) is not None for g in ("kp", "kd", "ki")):
        raise InvalidValue("--kp, --kd and --ki set the CCTC gains; the Ziegler-Nichols controller takes zn_ku, zn_tu "
                           "and zn_N (an experiment file's [experiment])")
    gains = Gains.of(*(gain(g.lower(), g, DEFAULT_GAINS[g]) for g in ("Kp", "Kd", "Ki")), m=m)

    # A progress bar on stderr for runs long enough to notice (about a second or more).
    from oscarm.runtime.simulation import check_substeps

    check_substeps(experiment, args.allow_large)  # before the kernel is built
    long_run = experiment.n_samples * experiment.substeps > 2_000_000
    sim = Simulator(experiment, description.params)
    result = sim.run(
        gains, allow_unstable=args.allow_unstable, allow_large=args.allow_large, store_trajectories=bool(args.out),
        progress=long_run and not args.quiet and not args.json)
    summary = result.summary(0)
    public = {axis: summary[axis] for axis in result.task_axes}
    public.update({k: summary[k] for k in ("base_rms", "base_peak", "diverged", "diverged_at", "diverged_reason")})
    public["variant"] = result.provenance["variant"]
    public["q0"] = dict(result.provenance["q0"])
    public["q0_source"] = _q0_source(args, experiment, result.provenance["q0_source"])
    public["passive_base_joints"] = list(sim.loop.passive_joints)
    public["effort_rms"] = summary["effort_rms"]
    if args.out:
        columns, data = trajectory_table(result, description.structure.coordinate_types)
        title = (f"{experiment.label} ({experiment.mode}), Kp={gains.Kp[0].tolist()}, "
                 f"Kd={gains.Kd[0].tolist()}, Ki={gains.Ki[0].tolist()}")
        record = {"metrics": summary, "experiment": _jsonable(fields_of(experiment)), "gains": {
            "Kp": gains.Kp[0].tolist(), "Kd": gains.Kd[0].tolist(), "Ki": gains.Ki[0].tolist()},
            "provenance": result.provenance}
        files = {
            "trajectory.csv": lambda path: write_csv(path, columns, data),
            "metrics.json": lambda path: write_json(path, record),
            "response.png": lambda path: plot_response(result, path, title=title),
            "result.npz": result.save,  # the whole result, for SimulationResult.load
        }
        if args.animate:
            from oscarm.runtime.output import animate, animation_frames, is_paper_arm

            # The paper's 2R as Eq. 30 draws it; any other arm from its own kinematics.
            chain = (None if is_paper_arm(result.joint_names, description.params.names)
                     else description.chain_points(result.q[0, animation_frames(result)]))
            files["animation.gif"] = lambda path: animate(result, path, chain=chain)
        write_outputs(args.out, files)
    if args.json:
        print(json.dumps(public, allow_nan=False))
    elif not args.quiet:
        settings = (f"Kp = {gains.Kp[0].tolist()}, Kd = {gains.Kd[0].tolist()}, Ki = {gains.Ki[0].tolist()}"
                    if experiment.controller != "zn" else
                    f"zn_ku = {experiment.zn_ku:g}, zn_tu = {experiment.zn_tu:g} s, zn_N = {experiment.zn_N:g}")
        print(f"{experiment.label} ({experiment.mode}, {experiment.reference}), T = {experiment.T:g} s, "
              f"horizon {experiment.horizon:g} s; {settings}")
        units = "m" if all(a not in ROTATION_AXES for a in result.task_axes) else "m|rad"
        print(f"{'axis':<6}{f'RMS e [{units}]':>14}{'settling [s]':>14}{'overshoot [1]':>15}"
              f"{f'  steady-state [{units}]':>18}")
        def fmt(x, f):
            width = "".join(ch for ch in f.split(".")[0] if ch.isdigit())
            return format("-", f">{width}") if x is None else format(x, f)

        for axis in result.task_axes:
            d = summary[axis]
            print(f"{axis:<6}{fmt(d['rms'], '14.6g')}{fmt(d['settling_time'], '14.4g')}{fmt(d['overshoot'], '15.4g')}"
                  f"{fmt(d['steady_state_error'], '18.4g')}")
        rms, peak = summary["base_rms"], summary["base_peak"]
        if isinstance(rms, dict):  # a base of several joints (m or rad each)
            for joint in rms:
                unit = result.provenance["base_units"][joint]
                print(f"base {joint} from equilibrium: RMS {fmt(rms[joint], '.4g')} {unit}, "
                      f"peak {fmt(peak[joint], '.4g')} {unit}")
        else:
            unit = "rad" if sim.loop.joint_types[sim.loop.base].startswith("R") else "m"
            print(f"base from equilibrium: RMS {fmt(rms, '.4g')} {unit}, peak {fmt(peak, '.4g')} {unit}")
        if summary["diverged"]:
            print(f"DIVERGED at t = {summary['diverged_at']:.4g} s ({summary['diverged_reason']})")
        if args.out:
            print(f"wrote {', '.join(files)} to {args.out}")
    return 0


def fields_of(experiment) -> dict:
    return {f: getattr(experiment, f) for f in experiment.__dataclass_fields__}


def _jsonable(data: dict) -> dict:
    out = {}
    for key, value in data.items():
        if isinstance(value, float) and not np.isfinite(value):
            value = None if np.isnan(value) else ("inf" if value > 0 else "-inf")
        elif isinstance(value, tuple):
            value = list(value)
        elif hasattr(value, "items"):
            value = dict(value)
        out[key] = value
    return out


def _zeta(text) -> float:
    try:
        return float(text)
    except ValueError:
        raise InvalidValue(f"--zeta expects a number in [0, 1] (got {text!r})") from None


def _responses(args) -> tuple[tuple[str, ...] | None, tuple[float, ...] | None]:
    """``--responses`` and ``--weights`` as names and numbers (None where not given)."""
    responses = tuple(r.strip() for r in args.responses.split(",")) if args.responses else None
    weights = None
    if args.weights:
        if not responses:
            raise InvalidValue("--weights weighs --responses: name them")
        weights = tuple(_vector(args.weights, "weights").tolist())
    return responses, weights


def _print_table(table, paper=None) -> None:
    from oscarm.tuning.sweeps import table_markdown

    print(table_markdown(table, paper))
    order = sorted(table.rank, key=table.rank.get)
    print("ranking: " + " > ".join(order))


def _axes(text: str, task_axes: tuple[str, ...]) -> tuple[str, ...]:
    """``--axis NAME[,NAME...]|all`` (``both``: ``all`` on a two-axis model) as task axes."""
    if text in ("all", "both"):
        if text == "both" and len(task_axes) != 2:
            raise InvalidValue(f"--axis both is for two task axes; this model has {len(task_axes)} "
                              f"({', '.join(task_axes)}): use all")
        return task_axes
    axes = tuple(a.strip() for a in text.split(","))
    for axis in axes:
        if axis not in task_axes:
            raise InvalidValue(f"unknown axis {axis!r} (one of {', '.join(task_axes)}, or all)")
    if len(set(axes)) != len(axes):
        raise InvalidValue(f"--axis names an axis twice ({text!r})")
    return axes


def cmd_sweep(args) -> int:
    from oscarm.simulation import Simulator
    from oscarm.tuning.sweeps import PAPER_X_J, sweep

    description = _description(args)
    experiment = _experiment_of_config(args, description)
    simulator = Simulator(experiment, description)
    axes = _axes(args.axis, simulator.task_axes)
    responses, weights = _responses(args)
    tables = {axis: sweep(axis, simulator=simulator, zeta=_zeta(args.zeta), form=args.form, responses=responses,
                          weights=weights) for axis in axes}
    if args.json:
        data = tables[axes[0]].as_dict() if len(axes) == 1 else {axis: t.as_dict() for axis, t in tables.items()}
        print(json.dumps(data, allow_nan=False))
    elif not args.quiet:
        paper_run = _paper_run(experiment, simulator.description) and all(t.form != "range" for t in tables.values())
        for axis, table in tables.items():
            paper = PAPER_X_J.get(axis) if paper_run else None
            print(f"grey relational analysis, {axis} axis (Eqs. 24-29); paper's Table {1 if axis == 'x' else 2} beside ours"
                  if paper else f"grey relational analysis, {axis} axis")
            _print_table(table, paper)
    return 0



def cmd_gra(args) -> int:
    from dataclasses import replace

    from oscarm.runtime.output import write_json, write_outputs
    from oscarm.tuning.grey import grey_relational_grades, multi_response_grades
    from oscarm.tuning.sweeps import grading, read_measurements, table_markdown

    responses, weights = _responses(args)
    responses, weights, form = grading(responses, weights, args.form)
    values, gains = read_measurements(args.file, responses)
    if form == "range":
        rows = {f: [{"rms": x} for x in v] for f, v in values.items()} if responses == ("rms",) else values
        table = multi_response_grades(rows, responses, weights, gains=gains, zeta=_zeta(args.zeta))
    else:
        table = grey_relational_grades(values, gains, zeta=_zeta(args.zeta), form=form)
    table = replace(table, provenance={"source": str(args.file)})
    prediction = None
    if args.predict:
        from oscarm.tuning.gm11 import predict_families

        if table.responses != ("rms",):
            raise InvalidValue("--predict forecasts the RMS error x_j (GM(1,1), Section 3.1): grade rms alone with it")

        prediction = predict_families(table)
    record = {**table.as_dict(), **({"prediction": prediction} if prediction is not None else {})}
    if args.out:
        def write_csv(path):
            import csv

            with open(path, "w", newline="") as fh:
                w = csv.writer(fh)
                if table.form != "range":
                    # x_j in the measurements file's unit
                    w.writerow(["family", "gain", "value", "x_j", "x_i", "delta", "gamma", "Gamma", "rank"])
                else:
                    w.writerow(["family", "gain", "value", *(f"{r} {q}" for r in table.responses
                                                             for q in ("value", "normalised", "delta", "gamma")),
                                "grade", "Gamma", "rank"])
                for family, designs in table.families.items():
                    for d in designs:
                        (gain, value), = d.gains.items()
                        if table.form != "range":
                            w.writerow([family, gain, value, d.x_j, d.x_i, d.delta, d.gamma, table.Gamma[family],
                                        table.rank[family]])
                            continue
                        detail = [d.responses[r][q] for r in table.responses
                                  for q in ("value", "normalised", "delta", "gamma")]
                        w.writerow([family, gain, value, *detail, d.grade, table.Gamma[family], table.rank[family]])

        write_outputs(args.out, {
            "grey.csv": write_csv,
            "grey.json": lambda path: write_json(path, record),
            "grey.md": lambda path: path.write_text(table_markdown(table) + "\n"),
        })
    if args.json:
        print(json.dumps(record, allow_nan=False))
    elif not args.quiet:
        _print_table(table)
        for family, forecast in (prediction or {}).items():
            print(f"GM(1,1) forecast (Section 3.1): {family} = {forecast['gain']:g}: x_j = {forecast['x_j']:.5f} m "
                  f"(fit error {forecast['fit_error']:.1%})")
    return 0


def cmd_tune(args) -> int:
    from dataclasses import replace

    from oscarm.simulation import Simulator
    from oscarm.tuning.modification import (
        FIG7,
        PAPER_SEQUENCE_X,
        PAPER_SEQUENCE_Y,
        ZN_HORIZON,
        modification_process,
        zn_comparison,
    )

    # The process's start comes from the one definition the flowchart draws (FIG7).
    start = _vector(args.start, "start") if args.start is not None else np.array(FIG7.start)
    if start.size != 3:
        raise InvalidValue(f"--start needs 3 values KP,KD,KI (got {start.size})")
    zn_horizon = ZN_HORIZON if args.zn_horizon is None else _seconds(args.zn_horizon, "--zn-horizon")
    description = _description(args)
    experiment = _experiment_of_config(args, description)
    sim = Simulator(experiment, description)
    axes = _axes(args.axis, tuple(sim.task_axes))
    responses, weights = _responses(args)
    search = {}
    if args.gain_range is not None:
        try:
            lo, hi = (float(x) for x in args.gain_range.split(":"))
        except ValueError:
            raise InvalidValue(f"--gain-range expects LO:HI (got {args.gain_range!r})") from None
        search["gain_range"] = (lo, hi)
    if args.points is not None:
        search["points"] = _count(args.points, "points")
    result = modification_process(tuple(start), axes, simulator=sim, responses=responses, weights=weights, **search)
    comparison = None
    if args.zn:
        # The same model and experiment, over the comparison's horizon; ZN at the paper's k_u, t_u.
        zn_experiment = replace(experiment, horizon=zn_horizon)
        comparison = zn_comparison(result.final, simulator=sim.with_experiment(zn_experiment),
                                   zn_simulator=Simulator(replace(zn_experiment, controller="zn"), description))
    if args.json:
        data = {**result.as_dict(), "variant": "parametric" if sim.loop.parametric else "baked"}
        if comparison:
            data["ziegler_nichols_comparison"] = comparison.as_dict()
        print(json.dumps(data, allow_nan=False))
        return 0
    if args.quiet:
        return 0
    # The paper's printed sequence beside ours on the paper's own model only.
    paper = {"x": PAPER_SEQUENCE_X, "y": PAPER_SEQUENCE_Y} if _paper_run(experiment, sim.description) else {}
    print(f"Fig. 7 modification process from Kp, Kd, Ki = {tuple(start.tolist())}; order by grey rank: "
          + "; ".join(f"{a}: {' > '.join(o)}" for a, o in result.order.items()))
    print(f"{'axis':<5}{'tuned':<7}{'Kp':>9}{'Kd':>9}{'Ki':>9}{'RMS e':>12}{'settling [s]':>14}{'overshoot':>11}"
          f"{'steady':>12}  unit" + ("   paper (Kp, Kd, Ki)" if paper else ""))
    counters = {}
    for s in result.steps:
        i = counters.get(s.axis, 0)
        counters[s.axis] = i + 1
        ref = paper.get(s.axis, [])
        settle = "-" if s.settling_time is None else f"{s.settling_time:.3f}"
        overshoot = "-" if s.overshoot is None else f"{s.overshoot:.3g}"
        print(f"{s.axis:<5}{s.tuned or 'start':<7}{s.gains['Kp']:9.3g}{s.gains['Kd']:9.3g}{s.gains['Ki']:9.3g}"
              f"{s.rms:12.5g}{settle:>14}{overshoot:>11}{s.steady_state_error:12.3g}  {axis_unit(s.axis):<4}"
              f"   {ref[i] if i < len(ref) else ''}".rstrip())
    if comparison:
        zx = comparison.as_dict()
        print(f"Ziegler-Nichols (k_u = {experiment.zn_ku:g}, t_u = {experiment.zn_tu:g}) "
              f"vs grey-tuned over {comparison.horizon:g} s:")
        verdict = zx["ziegler_nichols"]["stability"]
        if not verdict["stable"]:
            if verdict["test"] == "jury":
                why = f"Jury: spectral radius {verdict['radius']:.6g}"
            elif verdict["radius"] >= 0:
                why = f"Routh: largest pole real part {verdict['radius']:.6g}"
            else:
                why = f"RK4 at dt = {experiment.dt:g} s: one step multiplies its fastest mode by {verdict['rk4_growth']:.6g}"
            print(f"  the Ziegler-Nichols loop is unstable ({why}); run as given:")
        for name in ("ziegler_nichols", "grey"):
            metrics = zx[name]["metrics"]
            if metrics["diverged"]:
                print(f"  {name:<16}diverged at t = {metrics['diverged_at']:.3f} s ({metrics['diverged_reason']})")
                continue
            for axis in axes:
                d = metrics[axis]
                unit = axis_unit(axis)
                print(f"  {name:<16}{axis}: RMS {_shown(d['rms'], '.5f')} {unit}, "
                      f"settling {_shown(d['settling_time'], '.3f')} s, overshoot {_shown(d['overshoot'], '.3f')}, "
                      f"steady-state {_shown(d['steady_state_error'], '.3g')} {unit}")
    return 0


def _shown(value, spec: str) -> str:
    """A metric for the text output: ``-`` where there is none (JSON's null)."""
    return "-" if value is None else format(value, spec)


def _range_option(text: str, name: str, log: bool) -> np.ndarray:
    """``--kp LO:HI:N`` as its values."""
    from oscarm.tuning.study import gain_values

    parts = text.split(":")
    try:
        if len(parts) != 3:
            raise ValueError
        lo, hi, n = float(parts[0]), float(parts[1]), int(parts[2])
    except ValueError:
        raise InvalidValue(f"--{name} expects LO:HI:N (got {text!r})") from None
    return gain_values(lo, hi, n, log=log, what=f"--{name}")


def _study_options(args) -> dict:
    """The study options of ``args`` (--out, --chunk, --resume, --force, --workers, --scheduler,
    --timeout, the progress bar) as grid's and montecarlo's keywords."""
    try:
        timeout = float(args.timeout)
    except ValueError:
        raise InvalidValue(f"--timeout expects seconds (got {args.timeout!r})") from None
    return {"out": args.out, "chunk": _count(args.chunk, "chunk"), "resume": args.resume, "force": args.force,
            "progress": not (args.quiet or args.json), "workers": None if args.workers is None else
            _count(args.workers, "workers"), "scheduler": args.scheduler, "timeout": timeout}


def _print_study(args, result) -> int:
    if args.json:
        print(json.dumps(result.as_dict(), allow_nan=False))
    elif not args.quiet:
        best = f"; best {result.best}" if result.best else ""
        print(f"wrote {result.designs} designs in {result.chunks} parts to {result.out} ({result.diverged} diverged, "
              f"{result.seconds:g} s){best}")
    return 0


def _study_simulator(args):
    from oscarm.simulation import Simulator

    description = _description(args)
    experiment, _ = _experiment(args, description)
    return Simulator(experiment, description.params)


def cmd_grid(args) -> int:
    from oscarm.tuning.study import grid

    sim = _study_simulator(args)
    axes = _axes(args.axis, tuple(sim.task_axes))
    values = {g: _range_option(getattr(args, g), g, args.log) for g in ("kp", "kd", "ki")}
    return _print_study(args, grid(*values.values(), simulator=sim, axes=axes, **_study_options(args)))


def cmd_montecarlo(args) -> int:
    from oscarm.experiment import DEFAULT_GAINS, Gains
    from oscarm.tuning.study import montecarlo

    sim = _study_simulator(args)
    m = len(sim.task_axes)
    gains = Gains.of(*(_vector_option(getattr(args, g.lower()), g.lower(), m) if getattr(args, g.lower())
                       else np.full(m, DEFAULT_GAINS[g]) for g in ("Kp", "Kd", "Ki")), m=m)
    try:
        spread = float(args.spread)
    except ValueError:
        raise InvalidValue(f"--spread expects a number in (0, 1) (got {args.spread!r})") from None
    return _print_study(args, montecarlo(_count(args.samples, "samples"), spread, _count(args.seed, "seed"),
                                         simulator=sim, gains=gains, **_study_options(args)))


def cmd_reproduce(args) -> int:
    from oscarm.experiment import load_experiment
    from oscarm.report import reproduce

    say = None if (args.quiet or args.json) else (lambda message: print(f"- {message}", file=sys.stderr, flush=True))

    experiment = load_experiment(args.config)[0] if args.config else None
    results = reproduce(args.out, quick=args.quick, progress=say, experiment=experiment, extended=args.extended)
    if args.json:
        print(json.dumps({"out": str(args.out), "provenance": results["provenance"],
                          "Gamma": {a: t["Gamma"] for a, t in results["tables"].items()},
                          "final_gains": results["modification"]["final"]}, allow_nan=False, default=str))
    elif not args.quiet:
        print(f"wrote {args.out}/report.md, report.html, results.json and the figures "
              f"({results['provenance']['seconds']} s)")
    return 0


def cmd_verify(args) -> int:
    from oscarm.verify import table, verify

    say = None if (args.quiet or args.json) else (lambda message: print(f"- {message}", file=sys.stderr, flush=True))
    result = verify(_description(args), samples=_count(args.samples, "samples"), seed=_count(args.seed, "seed"),
                    progress=say)
    if args.json:
        print(json.dumps(result.as_dict(), allow_nan=False))
    elif not args.quiet:
        print(f"model {result.model}: generated code against numeric Pinocchio and the properties of dynamics")
        print(table(result))
    return 0 if result.passed else 1


def _seconds(text: str, flag: str) -> float:
    """A positive finite duration of a flag, or one line."""
    value = checks.number(text, flag, parse_strings=True)
    if not value > 0:
        raise InvalidValue(f"{flag} must be > 0 s (got {text})")
    return value


def _count(text: str, name: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise InvalidValue(f"--{name} expects an integer (got {text!r})") from None


def cmd_bench(args) -> int:
    import subprocess
    from pathlib import Path

    from oscarm.symbolic import _bridge

    script = Path(_bridge.SOURCE_DIR) / "benchmarks" / "run.py"
    if not script.is_file():
        raise InvalidValue(f"no benchmarks at {script.parent} (oscarm bench runs from the source checkout)")
    cmd = ([sys.executable, str(script)] + (["--skip-build"] if args.skip_build else [])
           + (["--only", *args.only] if args.only else []) + (["--json", args.json] if args.json else []))
    return subprocess.call(cmd)


def cmd_clean(args) -> int:
    from oscarm.runtime.build import clean, generated_root

    removed = clean()
    if args.json:
        print(json.dumps({"folder": str(generated_root()), "removed": [p.name for p in removed]}))
    elif not args.quiet:
        print(f"removed {len(removed)} entr{'y' if len(removed) == 1 else 'ies'} from {generated_root()}")
    return 0


class _Parser(argparse.ArgumentParser):
    """argparse, but usage errors are one line like every other oscarm error."""

    def error(self, message):
        print(f"oscarm: error: {message} (see {self.prog} --help)", file=sys.stderr)
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="oscarm",
        description="Manipulators on oscillatory bases: symbolic dynamics, compiled code, control.",
    )
    from oscarm import __version__

    parser.add_argument("--version", action="version", version=f"oscarm {__version__}")
    verbs = parser.add_subparsers(dest="verb", metavar="VERB", required=True, parser_class=_Parser)

    def model_options(p):
        p.add_argument("--params", metavar="FILE", help="parameter file (TOML); default: the built-in model")
        p.add_argument("--set", action="append", metavar="NAME=VALUE", help="override a parameter (repeatable)")
        p.add_argument("--urdf", metavar="FILE", help="your own URDF/xacro in place of the parameter file's")
        p.add_argument("--base-joint", dest="base_joint", metavar="NAME[,NAME...]",
                       help="the oscillatory base's joint(s), prismatic or revolute (actuated unless the file's [base] says not)")
        p.add_argument("--tip-frame", dest="tip_frame", metavar="NAME", help="name of the end-effector frame (link)")
        output_options(p)

    def output_options(p, json_help="print one JSON object"):
        p.add_argument("--json", action="store_true", help=json_help)
        p.add_argument("--quiet", action="store_true", help="print nothing but errors (and --json)")

    def grey_options(p):
        p.add_argument("--zeta", default="0.5", metavar="Z", help="distinguishing coefficient of Eq. 28, in [0, 1]")
        p.add_argument("--form", metavar="paper|deng|range",
                       help="Eq. 26 as printed (default for the RMS alone), the unit-free Deng form, or the range form "
                            "(default for several responses)")
        response_options(p)

    def response_options(p):
        p.add_argument("--responses", metavar="R1,R2,...",
                       help="what is graded, from rms, settling_time, overshoot, steady_state_error, base_rms "
                            "(base_rms:JOINT for one joint of a base of several), effort_rms; default rms")
        p.add_argument("--weights", metavar="W1,W2,...", help="one per response, normalised; default equal")

    def start_pose_option(p):
        p.add_argument("--q0", metavar="NAME=VALUE,...",
                       help="start pose of arm joints [rad, m]; the rest: the parameter file's [initial], then automatic")

    def passive_base_option(p):
        p.add_argument("--passive-base", dest="passive_base", action="store_true",
                       help="the base has no actuator: CCTC through the coupling Jacobian J* (README, A passive base)")
        p.add_argument("--excitation-feedforward", dest="excitation_feedforward", action="store_true",
                       help="tell the controller the streamed excitation (anchor motion, forces), as a deck's "
                            "motion reference unit would")

    def experiment_options(p):
        p.add_argument("--config", metavar="FILE", help="experiment file (TOML: [experiment], [gains])")
        p.add_argument("--step", metavar="DX,DY",
                       help="step from the initial tip position, one per task axis, or one for every axis [m; rad on "
                            "rx, ry, rz]; default the Table 1 step (0 rad on rotational axes)")
        p.add_argument("--horizon", metavar="SECONDS", help="simulated time [s]; default 2")
        p.add_argument("--T", metavar="SECONDS", help="sampling period [s]; default 0.001")
        p.add_argument("--dt", metavar="SECONDS", help="RK4 step [s], dividing T; default T")
        p.add_argument("--mode", metavar="sampled|continuous", help="controller mode; default sampled")
        p.add_argument("--reference", metavar="step|quintic|circle", help="reference; default step")
        p.add_argument("--disturbance", metavar="KIND",
                       help="base excitation: none (default), impulse, sine, force:CSV, anchor:CSV, "
                            "anchor-sines:JOINT:AMP:FREQ:PHASE[;...], sea:jonswap|pm:HS:TP:SEED[:HEADING]")
        p.add_argument("--controller", metavar="cctc|zn", help="outer loop: PID of Eq. 18 or ZN of Eq. 31")
        p.add_argument("--pseudo-inverse", dest="pseudo_inverse", metavar="pinv|dls|dynamic", help="J+ of Eq. 13 or alternatives")
        p.add_argument("--null-space-gain", dest="null_space_gain", metavar="KN", help="null-space damping K_n [1/s]; default 0")
        p.add_argument("--estimate", metavar="model|paper-printed|paper-corrected", help="controller model (ACCTC)")
        p.add_argument("--model-error", dest="model_error", metavar="SPEC",
                       help="ACCTC parameter errors: m2=1.2,Kb=0.9 or uniform:0.1[:SEED]")
        p.add_argument("--initial-base-offset", dest="initial_base_offset", metavar="M[,M...]",
                       help="initial base offset from equilibrium [m or rad]: the excited base joint's, or one per base joint")
        p.add_argument("--initial-base-velocity", dest="initial_base_velocity", metavar="M/S[,M/S...]",
                       help="initial base velocity [m/s or rad/s]: the excited base joint's, or one per base joint")
        p.add_argument("--torque-limit", dest="torque_limit", metavar="N|N1,...,Nk|urdf",
                       help="actuator saturation [N or N m]: one for all, one per actuator, or the URDF effort limits")
        p.add_argument("--noise-std", dest="noise_std", metavar="STD",
                       help="white noise on the measured q and v [m, rad, m/s, rad/s]; default 0")
        p.add_argument("--noise-seed", dest="noise_seed", metavar="SEED", help="seed of that noise; default 0")
        p.add_argument("--quantization", metavar="STEP", help="encoder resolution of every joint [m or rad]; default 0 (exact)")
        p.add_argument("--circle-axes", dest="circle_axes", metavar="A,B",
                       help="the task axes of a circle reference's plane; default the first two")
        p.add_argument("--delay", action="store_true", help="the controller acts on the previous sample's measurement")
        passive_base_option(p)
        p.add_argument("--base-damping-gain", dest="base_damping_gain", metavar="KB",
                       help="damp a passive base through the arm's null space [1/s]; default 0")
        p.add_argument("--kernel", metavar="auto|expanded|staged",
                       help="the closed-loop kernel's code: the whole step expanded, or each RK4 stage's work "
                            "emitted once (builds 1.7-3x faster); default auto (staged from nq = 4)")

    gen = verbs.add_parser("generate", help="generate and compile the model's code, or a closed-loop kernel (or reuse it)")
    model_options(gen)
    gen.add_argument("--force", action="store_true", help="rebuild even if up to date (mends a corrupt folder)")
    gen.add_argument("--parametric", action="store_true",
                     help="the parametric variant (parameters as input p); with --closed-loop the parametric kernel, "
                          "refused for a model whose parameters do not all enter affinely (default there: the "
                          "variant simulate builds, parametric where it can be, else baked)")
    gen.add_argument("--closed-loop", dest="closed_loop", action="store_true",
                     help="the closed-loop kernel of the experiment the other flags describe (as simulate takes them)")
    gen.add_argument("--reference-path", dest="reference_path", action="store_true",
                     help="with --closed-loop: also compile CasADi's generated step (the emitted code's independent check)")
    experiment_options(gen)
    gen.set_defaults(run=cmd_generate)

    ev = verbs.add_parser("eval", help="evaluate the compiled dynamics at one state")
    model_options(ev)
    ev.add_argument("--q", required=True, metavar="Q1,Q2,...", help="configuration, model order [m, rad]")
    ev.add_argument("--v", metavar="V1,V2,...", help="velocity, model order [m/s, rad/s]; default 0")
    ev.set_defaults(run=cmd_eval)

    sim = verbs.add_parser("simulate", help="simulate the closed loop (CCTC, ACCTC, ZN) for one gain design")
    model_options(sim)
    experiment_options(sim)
    start_pose_option(sim)
    sim.add_argument("--kp", metavar="KX,KY", help="proportional gains per task axis [1/s^2]; default 40")
    sim.add_argument("--kd", metavar="KX,KY", help="derivative gains [1/s]; default 10")
    sim.add_argument("--ki", metavar="KX,KY", help="integral gains [1/s^3]; default 0")
    sim.add_argument("--allow-unstable", action="store_true",
                     help="run gains that violate Eq. 22 or whose loop as simulated is unstable (Jury when sampled, "
                          "RK4 at dt when continuous)")
    sim.add_argument("--allow-large", action="store_true",
                     help="run beyond the bounds of one run: more than 64 RK4 sub-steps per sample (T / dt), or "
                          "--out trajectories of more than min(4 GiB, RAM / 4)")
    sim.add_argument("--out", metavar="DIR", help="write trajectory.csv, metrics.json, response.png and result.npz "
                     "(SimulationResult.load) here")
    sim.add_argument("--animate", action="store_true", help="also write animation.gif of the arm on its base (needs --out)")
    sim.set_defaults(run=cmd_simulate)

    sw = verbs.add_parser("sweep", help="run the Tables 1-2 gain families and grade them (Eqs. 24-29)")
    model_options(sw)
    sw.add_argument("--axis", default="x", metavar="NAME[,NAME...]|all",
                    help="task axes swept and graded, one table each; default x")
    experiment_options(sw)
    start_pose_option(sw)
    grey_options(sw)
    sw.set_defaults(run=cmd_sweep)

    gr = verbs.add_parser("gra", help="grade your own measurements (CSV: family,gain,value,x_j)")
    gr.add_argument("file", metavar="FILE.csv", help="one row per design: family,gain,value,x_j (x_j in m)")
    gr.add_argument("--out", metavar="DIR", help="write grey.csv, grey.json and grey.md here")
    gr.add_argument("--predict", action="store_true",
                    help="forecast each family's next x_j by GM(1,1) (Section 3.1; 4 or more equally spaced gains)")
    output_options(gr)
    grey_options(gr)
    gr.set_defaults(run=cmd_gra)

    tu = verbs.add_parser("tune", help="the Fig. 7 modification process: tune gains in grey-rank order")
    model_options(tu)
    tu.add_argument("--start", metavar="KP,KD,KI",
                    help="initial gains on every axis; default Fig. 7's start, the paper's 50,60,70")
    tu.add_argument("--axis", default="all", metavar="NAME[,NAME...]|all",
                    help="axes to tune, in order (both: all of two); default all")
    experiment_options(tu)
    start_pose_option(tu)
    tu.add_argument("--gain-range", dest="gain_range", metavar="LO:HI",
                    help="the range each gain is searched over (log-spaced); default Fig. 7's 0.1:200")
    tu.add_argument("--points", metavar="N", help="values searched per gain; default 41")
    tu.add_argument("--zn", action="store_true", help="also compare with Ziegler-Nichols (Eq. 31), over --zn-horizon")
    tu.add_argument("--zn-horizon", dest="zn_horizon", metavar="SECONDS",
                    help="the Ziegler-Nichols comparison's horizon [s]; default 20 (the paper's Fig. 10)")
    response_options(tu)
    tu.set_defaults(run=cmd_tune)

    def study_options(p):
        p.add_argument("--out", required=True, metavar="DIR", help="the study folder: part-*.parquet and _study.json")
        p.add_argument("--chunk", default="10000", metavar="DESIGNS", help="designs per part; default 10000")
        p.add_argument("--resume", action="store_true", help="compute only the parts missing from DIR (the same study)")
        p.add_argument("--force", action="store_true", help="replace the study in DIR (its own files only)")
        p.add_argument("--workers", metavar="N",
                       help="run the chunks on a Dask LocalCluster of N single-threaded worker processes")
        p.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                       help="run the chunks on a running Dask cluster (whose workers build the kernel from the sources sent)")
        p.add_argument("--timeout", default="10", metavar="S", help="seconds to reach --scheduler; default 10")

    gd = verbs.add_parser("grid", help="every (Kp, Kd, Ki) of three ranges, streamed to a Parquet dataset")
    model_options(gd)
    experiment_options(gd)
    for g, unit in (("kp", "1/s^2"), ("kd", "1/s"), ("ki", "1/s^3")):
        gd.add_argument(f"--{g}", required=True, metavar="LO:HI:N", help=f"N values from LO to HI [{unit}]")
    gd.add_argument("--log", action="store_true", help="geometric spacing (LO > 0)")
    gd.add_argument("--axis", default="all", metavar="NAME[,NAME...]|all",
                    help="task axes given these gains (the others at 40, 10, 0); default all")
    study_options(gd)
    gd.set_defaults(run=cmd_grid)

    mc = verbs.add_parser("montecarlo", help="ACCTC under random model error, one row per sample, to a Parquet dataset")
    model_options(mc)
    experiment_options(mc)
    mc.add_argument("--samples", required=True, metavar="N", help="number of samples")
    mc.add_argument("--spread", required=True, metavar="S", help="factors from U(1 - S, 1 + S), 0 < S < 1")
    mc.add_argument("--seed", default="0", metavar="SEED", help="sample i draws from default_rng([SEED, i]); default 0")
    mc.add_argument("--kp", metavar="KX,KY", help="proportional gains per task axis [1/s^2]; default 40")
    mc.add_argument("--kd", metavar="KX,KY", help="derivative gains [1/s]; default 10")
    mc.add_argument("--ki", metavar="KX,KY", help="integral gains [1/s^3]; default 0")
    study_options(mc)
    mc.set_defaults(run=cmd_montecarlo)

    rp = verbs.add_parser("reproduce", help="run the paper's study and write a report with tables and figures")
    rp.add_argument("--out", default="out", metavar="DIR", help="report folder; default out/")
    rp.add_argument("--quick", action="store_true", help="a reduced study (short horizons) for tests")
    rp.add_argument("--extended", action="store_true",
                    help="add a section beyond the paper: a Panda holding a 6-D pose on a ship's deck under a sea "
                         "(needs example-robot-data)")
    rp.add_argument("--config", metavar="FILE", help="experiment file (TOML [experiment]) for the reference experiment")
    output_options(rp, "print a JSON summary")
    rp.set_defaults(run=cmd_reproduce)

    vf = verbs.add_parser("verify", help="check the generated code against numeric Pinocchio (exit 1 if a check fails)")
    model_options(vf)
    vf.add_argument("--samples", default="100", metavar="N", help="random states within the joint limits; default 100")
    vf.add_argument("--seed", default="0", metavar="S", help="seed of those states; default 0")
    vf.set_defaults(run=cmd_verify)

    bn = verbs.add_parser("bench", help="run benchmarks/ against the peers and print the ratio tables")
    bn.add_argument("--skip-build", action="store_true", help="do not time the one-time C++ build")
    bn.add_argument("--only", nargs="+", metavar="SECTION", choices=("dynamics", "closed_loop", "tuning", "real_arms"),
                    help="run only these sections (tuning needs closed_loop; real_arms needs example-robot-data)")
    bn.add_argument("--json", metavar="FILE", help="also write the raw results as JSON")
    bn.set_defaults(run=cmd_bench)

    cl = verbs.add_parser("clean", help="empty the generated-code folder")
    output_options(cl)
    cl.set_defaults(run=cmd_clean)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``oscarm`` console script; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    try:
        args = parser.parse_args(_join_vector_options(argv))
    except SystemExit as exc:  # usage errors (already printed as one line) and --help
        return int(exc.code or 0)
    previous = warnings.showwarning

    def showwarning(message, category, *where, **kwargs):
        """oscarm's warnings as one line (none with --quiet); other libraries' as they were."""
        if not issubclass(category, OscarmWarning):
            previous(message, category, *where, **kwargs)
        elif not getattr(args, "quiet", False):
            print(f"oscarm: warning: {message}", file=sys.stderr)

    try:
        if getattr(args, "out", None) is not None and not str(args.out).strip():
            raise InvalidValue("--out needs a folder name (got an empty one)")
        if getattr(args, "out", None):  # before any work: a study must not end in an unwritable folder
            from oscarm.runtime.output import check_output_folder

            check_output_folder(args.out)
        with warnings.catch_warnings():
            warnings.simplefilter("default", OscarmWarning)
            warnings.showwarning = showwarning
            return args.run(args)
    except InternalError as exc:  # a state oscarm should never reach: a bug, like the last clause
        return _internal_error(exc)
    except OscarmError as exc:
        print(f"oscarm: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("oscarm: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the reader went away (e.g. `| head`): not an error of ours
        sys.stderr.close()
        return 0
    except OSError as exc:  # a file the user can mend: permissions, a full disk, a folder in the way
        from oscarm.errors import file_problem

        print(f"oscarm: error: {_one_line(file_problem(exc))}", file=sys.stderr)
        return 2
    except Exception as exc:  # a bug: say so in one line, the traceback on request
        return _internal_error(exc)


def _internal_error(exc: Exception) -> int:
    """A bug of ours in one line, exit status 70 (re-raised with OSCARM_DEBUG=1)."""
    if os.environ.get("OSCARM_DEBUG") == "1":
        raise exc
    print(f"oscarm: internal error: {type(exc).__name__}: {_one_line(exc)} (OSCARM_DEBUG=1 shows the traceback)",
          file=sys.stderr)
    return 70


def _one_line(exc: BaseException) -> str:
    """An exception's message on one line."""
    return " ".join(str(exc).split()) or type(exc).__name__


if __name__ == "__main__":
    sys.exit(main())
