"""`oscarm reproduce`: the paper's study, run and written up as a report with tables and figures.

Every number in the report comes from the runs of one invocation: the Tables 1-2 sweeps, the
Fig. 7 modification process for X and Y, the Ziegler-Nichols comparison (Fig. 9), ACCTC under
model uncertainty (Fig. 12: parameter errors and the paper's printed model), and the base
vibration after a disturbance with and without tuned gains and null-space damping (a simulated
analogue of Fig. 10(c)). ``quick=True`` shortens the horizons for tests.

The report uses every stage (it builds its simulators from the model file), so it belongs to
the building layer, beside :mod:`oscarm.simulation`.
"""

from __future__ import annotations

import json
import platform
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from oscarm.errors import InternalError
from oscarm.experiment import DEFAULT_GAINS, TABLE_STEP, Experiment, Gains
from oscarm.machine import cpu_name
from oscarm.rig import run_rig
from oscarm.runtime.output import check_output_folder, write_outputs
from oscarm.simulation import Simulator, simulate
from oscarm.tuning.gm11 import predict_families
from oscarm.tuning.grey import grey_relational_grades
from oscarm.tuning.modification import (
    FIG7,
    PAPER_SEQUENCE_X,
    PAPER_SEQUENCE_Y,
    ZN_HORIZON,
    modification_process,
    zn_comparison,
)
from oscarm.tuning.search import robustness
from oscarm.tuning.sweeps import PAPER_GAMMA, PAPER_X_J, sweep, table_markdown


def _plot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(plt, fig, ax, path: Path) -> tuple[str, str]:
    """Write the figure and return its axis labels (the report records them)."""
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return ax.get_xlabel(), ax.get_ylabel()


def flowchart_figure(boxes: list[tuple[str, str]], path: Path) -> list[str]:
    """Fig. 7 as a flowchart: ``boxes`` (kind, text) top to bottom, joined by arrows (the
    process unrolled: one box per axis and gain, in the order run). Returns the texts drawn."""
    import textwrap

    plt = _plot()
    height = 0.9 * len(boxes) + 0.4
    fig, ax = plt.subplots(figsize=(7.5, height))
    ax.set_xlim(0, 10)
    ax.set_ylim(0, height)
    ax.axis("off")
    style = {"terminal": dict(boxstyle="round,pad=0.4", fc="#dde8f5"), "process": dict(boxstyle="square,pad=0.4", fc="white"),
             "decision": dict(boxstyle="darrow,pad=0.3", fc="#f5ecd7")}
    drawn, ys = [], []
    for k, (kind, text) in enumerate(boxes):
        y = height - 0.5 - 0.9 * k
        wrapped = "\n".join(textwrap.wrap(text, 70))
        ax.text(5, y, wrapped, ha="center", va="center", fontsize=7.5, bbox=dict(ec="black", **style[kind]))
        drawn.append(text)
        ys.append(y)
        if k:
            ax.annotate("", xy=(5, y + 0.3), xytext=(5, ys[k - 1] - 0.3), arrowprops=dict(arrowstyle="->"))
    ax.set_title("Fig. 7: the parameter modification process (as oscarm runs it)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return drawn


def _family_figure(table, axis: str, path: Path) -> None:
    """Figs. 5-6: tracking error (x_j) against each family's gain."""
    plt = _plot()
    fig, ax = plt.subplots(figsize=(6, 4))
    for family, designs in table.families.items():
        values = [d.gains[family] for d in designs]
        ax.plot(values, [d.x_j * 1e3 for d in designs], "o-", label=family)
    ax.set_xlabel("gain value [Kp: 1/s^2, Kd: 1/s, Ki: 1/s^3]")
    ax.set_ylabel(f"RMS tracking error x_j, {axis} [mm]")
    ax.grid(True, alpha=0.3)
    ax.legend()
    return _save(plt, fig, ax, path)


def _response_figure(results: list[tuple[str, object]], axis_index: int, path: Path, what: str = "H") -> None:
    plt = _plot()
    fig, ax = plt.subplots(figsize=(6, 4))
    for label, r in results:
        if what == "base":
            ax.plot(r.t, r.base[0] * 1e3, label=label)
        else:
            ax.plot(r.t, r.H[0, :, axis_index], label=label)
    if what == "base":
        ax.set_ylabel("base from equilibrium [mm]")
    else:
        ax.plot(results[0][1].t, results[0][1].Hd[0, :, axis_index], "k--", label="reference")
        ax.set_ylabel(f"tip {results[0][1].task_axes[axis_index]} [m]")
    ax.set_xlabel("time [s]")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    return _save(plt, fig, ax, path)


def _path_figure(results: list[tuple[str, object]], path: Path) -> None:
    """Figs. 8(c) and 12(c): the tip's path in the task plane against the target."""
    plt = _plot()
    fig, ax = plt.subplots(figsize=(5, 5))
    for label, r in results:
        ax.plot(r.H[0, :, 0], r.H[0, :, 1], label=label)
    r0 = results[0][1]
    ax.plot([r0.H0[0, 0]], [r0.H0[0, 1]], "ko", label="start")
    ax.plot([r0.Hd[0, -1, 0]], [r0.Hd[0, -1, 1]], "rx", ms=10, label="target")
    ax.set_xlabel(f"tip {r0.task_axes[0]} [m]")
    ax.set_ylabel(f"tip {r0.task_axes[1]} [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    return _save(plt, fig, ax, path)


#: Beside every figure whose base or joint motion the undamped self-motion shapes (README, "A
#: property of Eq. 19").
_SELF_MOTION = ("Caveat: exact CCTC (Eq. 19) cancels K x and D xdot and acts in the task space alone, so the "
                "self-motion (the null space of J: base and arm moving together while the tip holds) is undamped")
NULL_SPACE_CAVEAT = (_SELF_MOTION + "; the base motion shown depends on it, and rows with null-space damping "
                     "(K_n = 20, beyond the paper) show how much.")


#: The emulated rig's figures (:mod:`oscarm.rig`): file, runs, task axis, what is drawn, caption.
RIG_FIGURES = [
    ("fig10a_rig_x.png", "fig10a", 0, "H", "Fig. 10(a), emulated rig: X tip response through the paper's printed X "
                                           "sequence (Y at the start gains)"),
    ("fig10b_rig_y.png", "fig10b", 1, "H", "Fig. 10(b), emulated rig: Y tip response through our Fig. 7 process run on "
                                           "the rig (the paper prints no Y sequence; X at the printed final gains)"),
    ("fig10c_rig_base.png", "fig10a", 0, "base", "Fig. 10(c), emulated rig: base vibration through the printed X sequence "
                                                 "(the rig file's push on the base)"),
    ("fig11a_rig_x.png", "fig11", 0, "H", "Fig. 11(a), emulated rig: X, grey PID (printed X, our Y) against Ziegler-Nichols"),
    ("fig11b_rig_y.png", "fig11", 1, "H", "Fig. 11(b), emulated rig: Y, grey PID against Ziegler-Nichols"),
    ("fig11c_rig_base.png", "fig11", 0, "base", "Fig. 11(c), emulated rig: base vibration, grey PID against Ziegler-Nichols"),
    ("fig13a_rig_acctc_x.png", "fig13", 0, "H", "Fig. 13, emulated rig: X, grey PID with ACCTC (the rig file's model error)"),
    ("fig13b_rig_acctc_y.png", "fig13", 1, "H", "Fig. 13, emulated rig: Y, grey PID with ACCTC"),
]


def rig_markdown(rig: dict) -> list[str]:
    """The report's section on the emulated rig (results["rig"]): assumptions, tables, figures."""
    rows = [[name, f"`{entry['value']}`", entry["reason"]] for name, entry in rig["assumptions"].items()]
    md = ["## The paper's experiments, simulated on an emulated rig (Figs. 10, 11, 13)", "",
          "The paper's Figs. 10, 11 and 13 are measurements on its rig, which it describes in words only. These are "
          f"simulations of an emulated rig: the default model under the assumptions of `{rig['file']}` (oscarm.rig), "
          "every one listed here with its reason. They are not the paper's data.", "",
          _markdown_table(rows, ["value", "set to", "assumption"]), ""]

    def table(fig: str, what: str) -> list[str]:
        rows = []
        for name, s in rig["summary"][fig].items():
            cells = [s[a]["rms"] for a in ("x", "y")]
            rows.append([name, *("diverged" if c is None else f"{c:.5f}" for c in cells),
                         *("-" if s[a]["settling_time"] is None else f"{s[a]['settling_time']:.3f}" for a in ("x", "y")),
                         "diverged" if s["base_rms"] is None else f"{s['base_rms'] * 1e3:.3f}"])
        return [f"**{what}**", "", _markdown_table(rows, ["gains / controller", "RMS e x [m]", "RMS e y [m]",
                                                          "settling x [s]", "settling y [s]", "base RMS [mm]"]), ""]

    final = rig["final"]
    md += table("fig10a", "Fig. 10(a, c): the paper's printed X sequence, run as printed")
    zeta = ", ".join(f"{kd / (2 * kp ** 0.5):.2g}" for kp, kd, _ in rig["assumptions"]["sequence_x"]["value"])
    md += ["Under exact CCTC the X error obeys e'' + Kd e' + Kp e + Ki eps = 0 (Eq. 21), so the printed sequence's "
           f"Kd = 1 leaves it lightly damped: Kd / (2 sqrt(Kp)), the damping ratio of the ideal loop without Ki, is "
           f"{zeta} along the sequence (the RMS errors above show what the emulated rig makes of it; Fig. 10(a)). The printed "
           "gains are unlikely to be Eq. 18's in these units (the paper does not say which units its rig's gains "
           "take); we run them as printed and say so.", ""]
    md += table("fig10b", "Fig. 10(b): Y tuned by our Fig. 7 process on the emulated rig (not printed in the paper)")
    md += [f"Grey PID on the rig: X (Kp, Kd, Ki) = ({final['x']['Kp']:g}, {final['x']['Kd']:g}, {final['x']['Ki']:g}) "
           f"(printed), Y = ({final['y']['Kp']:.3g}, {final['y']['Kd']:.3g}, {final['y']['Ki']:.3g}) (ours).", ""]
    md += table("fig11", "Fig. 11: grey PID against Ziegler-Nichols (Eq. 31) on the emulated rig")
    md += table("fig13", "Fig. 13: grey PID with ACCTC (Eq. 20) on the emulated rig")
    for name, _, _, _, caption in RIG_FIGURES:
        md += [f"![{caption}]({name})", "", f"*{caption}; simulated.*", ""]
    return md + [RIG_NULL_SPACE_CAVEAT, ""]


#: The caveat beside the rig's figures, which have no null-space damped rows.
RIG_NULL_SPACE_CAVEAT = (_SELF_MOTION + " on the emulated rig too; the base motion of Figs. 10(c) and 11(c) depends "
                         "on it (the paper's Fig. 10(c) above shows the effect of null-space damping).")


def grey_scales(table) -> dict[str, dict[str, dict[str, float]]]:
    """A table's families graded three ways: Eq. 26 with x_j in m (the paper's, Tables 1-2), the
    same with x_j in mm, and Deng's unit-free form; ``{grading: {"Gamma": .., "rank": ..}}``."""
    x_j = {family: [d.x_j for d in designs] for family, designs in table.families.items()}
    gradings = {"m": grey_relational_grades(x_j, form="paper"),
                "mm": grey_relational_grades({f: [x * 1e3 for x in v] for f, v in x_j.items()}, form="paper"),
                "deng": grey_relational_grades(x_j, form="deng")}
    return {name: {"Gamma": dict(g.Gamma), "rank": dict(g.rank)} for name, g in gradings.items()}


def _ranking(rank: dict[str, int]) -> str:
    return " > ".join(sorted(rank, key=rank.get))


def _markdown_table(rows: list[list], header: list[str]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in rows:
        lines.append("| " + " | ".join(str(x) for x in row) + " |")
    return "\n".join(lines)


def reproduce(out: str | Path = "out", *, quick: bool = False, progress=None, experiment: Experiment | None = None,
              extended: bool = False) -> dict:
    """Run the study and write ``report.md``, ``report.html``, ``results.json`` and figures.

    Parameters
    ----------
    out : str or Path
        Folder of the report (written all-or-nothing).
    quick : bool
        A reduced study (1 s horizons) for tests.
    progress : callable, optional
        Called with a short message as each stage starts.
    experiment : Experiment, optional
        The reference experiment (default: the Table 1 step over 2 s at 1 ms).
    extended : bool
        Add a section beyond the paper: a Panda on a ship's deck (:mod:`oscarm.ship_deck`; it
        needs example-robot-data, which ``make test`` installs).

    Returns
    -------
    dict
        The results (the same numbers the report prints).
    """
    import casadi
    import pinocchio

    from oscarm import __version__

    check_output_folder(out)  # before the study, not after it
    say = progress or (lambda message: None)
    started = time.perf_counter()
    base = experiment or Experiment()
    if quick:
        base = replace(base, horizon=1.0)
    sim = Simulator(base)
    results: dict = {"quick": quick}
    figures = {}

    say("Tables 1-2: grey relational analysis of the gain families")
    tables = {axis: sweep(axis, simulator=sim) for axis in ("x", "y")}
    results["tables"] = {axis: t.as_dict() for axis, t in tables.items()}
    # Eq. 26's Delta = |x_i - x_j| has the unit of x_j: the same errors in mm, or graded by Deng's
    # unit-free form, rank the families otherwise (the report's "How far the ranking holds").
    results["grey_scales"] = {axis: grey_scales(t) for axis, t in tables.items()}
    # GM(1,1) of Section 3.1: each family's next x_j, from its four simulated ones.
    results["prediction"] = {axis: predict_families(t) for axis, t in tables.items()}

    say("Fig. 7: the modification process, X then Y")
    order = {axis: sorted(t.rank, key=t.rank.get) for axis, t in tables.items()}  # the sweeps just run
    plan = replace(FIG7, points=21) if quick else FIG7
    # Fig. 7's own range, whose top the least RMS reaches (Kp = 200): the report shows it.
    mod = modification_process(plan.start, plan.axes, order=order, simulator=sim, gain_range=plan.gain_range,
                               points=plan.points, warn_at_range_top=False)
    # Beside it, the process judging what Section 5.2 judges (README, "Several responses").
    responses = ("rms", "settling_time", "overshoot", "steady_state_error")
    multi = modification_process(plan.start, plan.axes, simulator=sim, gain_range=plan.gain_range,
                                 points=plan.points, responses=responses, warn_at_range_top=False)
    results["modification"] = mod.as_dict()
    results["modification_multi_response"] = multi.as_dict()
    # Every gain triple the tables and the processes ran, against the test of the loop as simulated
    # (Jury's when sampled): each as one design on every axis.
    def triples(designs):
        return Gains.of(*(np.array([[g[k]] for g in designs]) for k in ("Kp", "Kd", "Ki")))

    ran = {"Tables 1-2": [dict(d.gains) for t in tables.values() for ds in t.families.values() for d in ds],
           "Fig. 7 processes": [dict(st.gains) for m in (mod, multi) for st in m.steps]}
    results["stability"] = {}
    for name, designs in ran.items():
        st = sim.stability(triples(designs))
        results["stability"][name] = {
            "test": st.test, "unstable": int((~st.designs_stable).sum()), "largest_radius": float(st.radius.max()),
            "unstable_designs": [g for g, ok in zip(designs, st.designs_stable) if not ok]}

    say("Fig. 9: Ziegler-Nichols against the grey-tuned gains")
    zn_horizon = 5.0 if quick else ZN_HORIZON
    zn_base = replace(base, horizon=zn_horizon)
    results["ziegler_nichols"] = zn_comparison(mod.final, simulator=Simulator(zn_base),
                                               zn_simulator=Simulator(replace(zn_base, controller="zn"))).as_dict()

    say("Fig. 12: ACCTC under model uncertainty")
    tuned = mod.final_gains(("x", "y"))
    cases = {
        "CCTC (exact model)": replace(base),
        "ACCTC, m2 x 1.2, a1 x 0.95, Kb x 0.9": replace(base, model_error={"m2": 1.2, "a1": 0.95, "Kb": 0.9}),
        "ACCTC, the paper's printed model": replace(base, estimate="paper-printed"),
        "ACCTC, the paper's model corrected": replace(base, estimate="paper-corrected"),
    }
    acctc = {name: simulate(exp, tuned, allow_unstable=True) for name, exp in cases.items()}
    results["acctc"] = {name: r.summary() for name, r in acctc.items()}
    # The same on a passive base (README, "A passive base"): the controller's model now enters the
    # drift term J_p M_pp^-1 h_p, where the printed model's gravity term lands.
    passive = {name: simulate(replace(exp, passive_base=True), tuned, allow_unstable=True) for name, exp in cases.items()}
    results["acctc_passive_base"] = {name: r.summary() for name, r in passive.items()}

    say("ACCTC Monte Carlo: seeded model errors, with and without null-space damping")
    default_gains = {axis: dict(DEFAULT_GAINS) for axis in ("x", "y")}
    samples = 50 if quick else 200
    damped = {kn: Simulator(replace(base, null_space_gain=kn)) for kn in (0.0, 20.0)}
    results["monte_carlo"] = {
        f"{label}, K_n = {kn:g}": robustness(gains, simulator=damped[kn], spread=0.1, samples=samples, seed=0).as_dict()
        for label, gains in (("default gains (40, 10, 0)", default_gains), ("grey-tuned gains", mod.final))
        for kn in (0.0, 20.0)
    }

    say("Fig. 10(c): base vibration after a disturbance")
    disturbed = replace(base, step=(0.0, 0.0), disturbance="impulse", disturbance_amplitude=20.0,
                        disturbance_time=0.1, horizon=base.horizon)
    vibration = {
        "default gains (40, 10, 0)": simulate(disturbed),
        "default gains + null-space damping (K_n = 20)": simulate(replace(disturbed, null_space_gain=20.0)),
        "grey-tuned gains": simulate(disturbed, tuned, allow_unstable=True),
        "grey-tuned gains + null-space damping (K_n = 20)": simulate(replace(disturbed, null_space_gain=20.0), tuned,
                                                                    allow_unstable=True),
    }
    results["vibration"] = {name: r.summary() for name, r in vibration.items()}

    say("Figs. 10, 11, 13: the paper's experiments on the emulated rig")
    rig = run_rig(quick=quick, progress=say)
    results["rig"] = {"assumptions": {name: {"value": value, "reason": rig["rig"].assumptions[name]}
                                      for name, value in rig["rig"].values().items()},
                      "file": rig["rig"].path.name, "summary": rig["summary"], "modification": rig["modification"],
                      "final": rig["final"]}

    say("figures")
    step_runs = {}
    for a, axis in enumerate(("x", "y")):
        runs = []
        for s in [st for st in mod.steps if st.axis == axis]:
            # The other axis: default gains while X is tuned, X's final gains while Y is tuned.
            other = DEFAULT_GAINS if axis == "x" else mod.final["x"]
            K = {g: [s.gains[g], other[g]] if a == 0 else [other[g], s.gains[g]] for g in ("Kp", "Kd", "Ki")}
            label = f"{s.tuned or 'start'}: Kp={s.gains['Kp']:.3g}, Kd={s.gains['Kd']:.3g}, Ki={s.gains['Ki']:.3g}"
            runs.append((label, simulate(base, Gains.of(K["Kp"], K["Kd"], K["Ki"]), allow_unstable=True)))
        step_runs[axis] = runs
    zn_runs = [("Ziegler-Nichols", simulate(replace(base, controller="zn", horizon=zn_horizon))),
               ("grey-tuned", simulate(replace(base, horizon=zn_horizon), tuned, allow_unstable=True))]

    axes_of: dict[str, dict] = {}

    def fig(name, writer):
        def write(path):
            xlabel, ylabel = writer(path)
            axes_of[name] = {"xlabel": xlabel, "ylabel": ylabel}
        figures[name] = write

    # Fig. 7 drawn from the process definition the run used, with the order its sweeps found.
    results["flowchart"] = [text for _, text in plan.boxes(mod.order)]
    figures["fig7_flowchart.png"] = lambda p: flowchart_figure(plan.boxes(mod.order), p)
    fig("fig5_tracking_error_x.png", lambda p: _family_figure(tables["x"], "x", p))
    fig("fig6_tracking_error_y.png", lambda p: _family_figure(tables["y"], "y", p))
    fig("fig8a_modification_x.png", lambda p: _response_figure(step_runs["x"], 0, p))
    fig("fig8b_modification_y.png", lambda p: _response_figure(step_runs["y"], 1, p))
    final_runs = [step_runs["x"][0], step_runs["y"][-1]]
    fig("fig8c_tip_path.png", lambda p: _path_figure([("start (50, 60, 70)", final_runs[0][1]),
                                                      ("after the modification process", final_runs[1][1])], p))
    fig("fig12c_acctc_tip_path.png", lambda p: _path_figure(list(acctc.items()), p))
    fig("fig9a_zn_vs_grey_x.png", lambda p: _response_figure(zn_runs, 0, p))
    fig("fig9b_zn_vs_grey_y.png", lambda p: _response_figure(zn_runs, 1, p))
    fig("fig12a_acctc_x.png", lambda p: _response_figure(list(acctc.items()), 0, p))
    fig("fig12b_acctc_y.png", lambda p: _response_figure(list(acctc.items()), 1, p))
    fig("fig10c_base_vibration.png", lambda p: _response_figure(list(vibration.items()), 0, p, what="base"))
    rig_runs = {name: list(by_label.items()) for name, by_label in rig["runs"].items()}
    for name, runs, axis, what, _ in RIG_FIGURES:
        fig(name, lambda p, runs=runs, axis=axis, what=what: _response_figure(rig_runs[runs], axis, p, what=what))

    results["provenance"] = {
        "oscarm": __version__, "casadi": casadi.__version__, "pinocchio": pinocchio.__version__,
        "numpy": np.__version__, "python": platform.python_version(), "machine": platform.machine(),
        "cpu": cpu_name(), "seeds": "the Monte Carlo's model errors: numpy default_rng(0); nothing else is random",
        "kernel_hash": sim.loop.hash, "model": sim.description.params.name,
        "parameters": sim.description.params.values(), "seconds": None,
    }

    def mm(value):
        return "-" if value is None else f"{value * 1e3:.3f}"


    md = [f"# oscarm: the paper's study{' (quick)' if quick else ''}", "",
          "Every number below comes from the runs of this invocation (see results.json).", ""]
    for axis, number in (("x", 1), ("y", 2)):
        md += [f"## Table {number}: grey relational grade, {axis} direction", "",
               table_markdown(tables[axis], PAPER_X_J[axis] if not quick else None), "",
               "GM(1,1) forecast of each family's next x_j (Section 3.1), from its four values above: "
               + "; ".join(f"{family} = {f['gain']:g}: {f['x_j'] * 1e3:.3f} mm (fit error {f['fit_error']:.1%})"
                           for family, f in results["prediction"][axis].items()) + ".", "",
               f"![Fig. {5 if axis == 'x' else 6}](fig{5 if axis == 'x' else 6}_tracking_error_{axis}.png)", ""]
    horizon = f"{base.horizon:g} s" + (" (quick: the paper's horizon is 2 s)" if quick else "")
    md += ["## How far the ranking holds", "",
           f"The step of Tables 1-2, ({TABLE_STEP[0]:g}, {TABLE_STEP[1]:g}) m, was not printed: it is the least-squares "
           "fit of our exact-CCTC error RMS over 2 s at T = 1 ms to the printed x_j columns, one amplitude per axis. With exact "
           "CCTC the error obeys e'' + Kd e' + Kp e + Ki eps = 0 whatever the robot, so x_j scales with the step: "
           "the fit makes the level of x_j match by construction, and what the tables test is its shape across "
           "the 12 designs (within 1 % of every printed value, 2 s horizon). Eq. 26 grades Delta = |x_i - x_j|, "
           "which carries the unit of x_j: the same errors in millimetres, or graded by Deng's unit-free "
           "Delta = |1 - x_i|, rank the families otherwise. Grades from this run's x_j "
           f"({horizon}), beside the paper's printed Gamma:", ""]
    rows = []
    for axis, number in (("x", 1), ("y", 2)):
        scales, printed = results["grey_scales"][axis], PAPER_GAMMA[axis]
        paper_rank = {f: 1 + sorted(printed.values(), reverse=True).index(v) for f, v in printed.items()}
        for family in printed:
            rows.append([f"Table {number} ({axis})" if family == "Kp" else "", family,
                         f"{printed[family]:.5f} ({paper_rank[family]})",
                         *(f"{scales[k]['Gamma'][family]:.5f} ({scales[k]['rank'][family]})" for k in ("m", "mm", "deng"))])
        rows.append(["", "ranking", _ranking(paper_rank), *(_ranking(scales[k]["rank"]) for k in ("m", "mm", "deng"))])
    md += [_markdown_table(rows, ["table", "family", "paper Gamma (rank)", "ours, x_j in m (rank)",
                                  "ours, x_j in mm (rank)", "ours, Deng form (rank)"]), "",
           "The paper's ranking Kd > Kp > Ki, and the order Fig. 7 tunes in, is that of Eq. 26 with x_j in metres; "
           "it is a property of the unit as much as of the gains.", ""]
    rows = []
    paper = {"x": PAPER_SEQUENCE_X, "y": PAPER_SEQUENCE_Y}
    counters = {}
    for s in mod.steps:
        i = counters.get(s.axis, 0)
        counters[s.axis] = i + 1
        rows.append([s.axis, s.tuned or "start", f"{s.gains['Kp']:.3g}", f"{s.gains['Kd']:.3g}", f"{s.gains['Ki']:.3g}",
                     f"{s.rms:.5f}", "-" if s.settling_time is None else f"{s.settling_time:.3f}",
                     f"{s.steady_state_error:.3g}", str(paper[s.axis][i]) if i < len(paper[s.axis]) else ""])
    md += ["## Fig. 7: the modification process", "", "![Fig. 7](fig7_flowchart.png)", "",
           _markdown_table(rows, ["axis", "tuned", "Kp", "Kd", "Ki", "RMS e [m]", "settling [s]", "steady-state [m]",
                                  "paper (Kp, Kd, Ki)"]),
           "", "![Fig. 8(a)](fig8a_modification_x.png)", "![Fig. 8(b)](fig8b_modification_y.png)",
           "![Fig. 8(c)](fig8c_tip_path.png)", ""]
    rows = []
    for label, process in (("RMS alone (the paper's)", mod), ("grade over " + ", ".join(responses), multi)):
        for axis in ("x", "y"):
            last = [st for st in process.steps if st.axis == axis][-1]
            rows.append([label, axis, f"{last.gains['Kp']:.3g}", f"{last.gains['Kd']:.3g}", f"{last.gains['Ki']:.3g}",
                         f"{last.rms:.5f}", "-" if last.settling_time is None else f"{last.settling_time:.3f}",
                         "-" if last.overshoot is None else f"{last.overshoot:.3f}", f"{last.steady_state_error:.3g}"])
    md += ["### The same process judged on several responses (beyond the paper)", "",
           "Fig. 7 keeps the value of least RMS error, so Kp runs to the search's bound with a large overshoot; "
           "Section 5.2 judges settling time and steady-state error too. Here each 1-D search keeps instead the "
           "candidate of largest grey grade over the four responses, equally weighted, in the range form "
           "(README, \"Several responses\"); the grey order of the gains comes from sweeps graded the same way.", "",
           _markdown_table(rows, ["objective", "axis", "Kp", "Kd", "Ki", "RMS e [m]", "settling [s]", "overshoot [1]",
                                  "steady-state [m]"]), ""]
    checks = "; ".join(f"{name}: {st['unstable']} unstable ({'Jury' if st['test'] == 'jury' else 'Routh, RK4'}), largest "
                       f"{'spectral radius' if st['test'] == 'jury' else 'pole real part'} {st['largest_radius']:.6f}"
                       + "".join(f" [unstable: Kp={g['Kp']:g}, Kd={g['Kd']:g}, Ki={g['Ki']:g}]"
                                 for g in st["unstable_designs"])
                       for name, st in results["stability"].items())
    md += ["### Stability of the sampled loop", "",
           f"Every gain triple run above, tested as the loop is simulated ({base.mode} mode, T = {base.T * 1e3:g} ms; "
           f"README, \"Stability of the sampled loop\"): {checks}. Routh's Eq. 22 alone would pass sampled designs "
           "that Jury's test refuses (Kd = 2500 at 1 ms diverges at 0.037 s).", ""]
    z = results["ziegler_nichols"]
    rows = []
    for name in ("ziegler_nichols", "grey"):
        for axis in ("x", "y"):
            d = z[name]["metrics"][axis]
            rows.append([name, axis, f"{d['rms']:.5f}", "-" if d["settling_time"] is None else f"{d['settling_time']:.3f}",
                         f"{d['overshoot']:.3f}", f"{d['steady_state_error']:.3g}"])
    md += [f"## Fig. 9: Ziegler-Nichols (k_u = {base.zn_ku:g}, t_u = {base.zn_tu:g}) against the grey-tuned gains, "
           f"{zn_horizon:g} s", "",
           _markdown_table(rows, ["controller", "axis", "RMS e [m]", "settling [s]", "overshoot [1]", "steady-state [m]"]),
           "", "![Fig. 9(a)](fig9a_zn_vs_grey_x.png)", "![Fig. 9(b)](fig9b_zn_vs_grey_y.png)", ""]
    rows = [[name, f"{s['x']['rms']:.5f}" if s["x"]["rms"] is not None else "diverged",
             f"{s['y']['rms']:.5f}" if s["y"]["rms"] is not None else "diverged", str(s["diverged"])]
            for name, s in results["acctc"].items()]
    md += ["## Fig. 12: ACCTC under model uncertainty (grey-tuned gains)", "",
           _markdown_table(rows, ["controller model", "RMS e x [m]", "RMS e y [m]", "diverged"]), "",
           "![Fig. 12(a)](fig12a_acctc_x.png)", "![Fig. 12(b)](fig12b_acctc_y.png)",
           "![Fig. 12(c)](fig12c_acctc_tip_path.png)", "", NULL_SPACE_CAVEAT + " (The Monte Carlo below runs ACCTC "
           "with and without it.)", ""]

    def rms_or_diverged(value):
        return "diverged" if value is None else f"{value:.5f}"

    rows = [[name, rms_or_diverged(s["x"]["rms"]), rms_or_diverged(s["y"]["rms"]), mm(s["base_rms"]),
             str(s["diverged"])] for name, s in results["acctc_passive_base"].items()]
    md += ["### The same on a passive base (beyond the paper)", "",
           "No force on the base: the controller commands the arm alone through the coupling Jacobian "
           "J* = J_a - J_p M_pp^-1 M_pa, and its model of the base's rows enters the drift term J_p M_pp^-1 h_p "
           "(README, \"A passive base\"). The printed model's gravity term (which the corrected one mends) lands "
           "there rather than in an actuator's force.", "",
           _markdown_table(rows, ["controller model", "RMS e x [m]", "RMS e y [m]", "base RMS [mm]", "diverged"]), ""]

    rows = [[name, f"{r['diverged']} of {r['samples']}", mm(r["x"]["mean"]), mm(r["x"]["p95"]), mm(r["y"]["mean"]),
             mm(r["y"]["p95"])] for name, r in results["monte_carlo"].items()]
    md += ["## ACCTC Monte Carlo: every mass, length and the spring of the controller's model off by up to 10 %", "",
           f"{samples} seeded draws from U(0.9, 1.1) per parameter (the same draws in every row); a sample diverges "
           "when the base leaves its bound or a joint its limits. Exact CCTC leaves the self-motion undamped, so "
           "model errors push the base along the null space until it leaves the bound; null-space damping "
           "(K_n = 20) keeps most samples in.", "",
           _markdown_table(rows, ["gains, null-space damping", "diverged", "RMS e x mean [mm]", "RMS e x p95 [mm]",
                                  "RMS e y mean [mm]", "RMS e y p95 [mm]"]), ""]
    rows = [[name, f"{s['base_rms'] * 1e3:.3f}" if s["base_rms"] is not None else "diverged",
             f"{s['base_peak'] * 1e3:.3f}" if s["base_peak"] is not None else "diverged"]
            for name, s in results["vibration"].items()]
    md += ["## Fig. 10(c), simulated: base vibration after a 20 N, 10 ms push on the base", "",
           _markdown_table(rows, ["gains", "base RMS [mm]", "base peak [mm]"]), "",
           "![Fig. 10(c)](fig10c_base_vibration.png)", "", NULL_SPACE_CAVEAT, ""]
    md += rig_markdown(results["rig"])
    if extended:
        from oscarm.ship_deck import BASE_DAMPING, run_ship_deck, ship_deck_figures, ship_deck_markdown

        # Quick: 2 s of the first case alone (one 11-coordinate kernel to build, not two).
        study = run_ship_deck(horizon=2.0 if quick else 10.0, progress=say,
                              cases=(next(iter(BASE_DAMPING)),) if quick else None)
        figures.update(ship_deck_figures(study["runs"]))
        md += ship_deck_markdown(study)
        results["ship_deck"] = {"summary": study["summary"], "sea": study["sea"], "horizon": study["experiment"].horizon}
    results["provenance"]["seconds"] = round(time.perf_counter() - started, 2)
    md += ["## Provenance", "", "```", json.dumps(results["provenance"], indent=2), "```", ""]
    report = "\n".join(md)
    files = dict(figures)  # drawn into the staging folder first (write_outputs keeps this order)
    files["report.md"] = lambda p: p.write_text(report)
    # report.html carries its figures itself (a page that can be mailed or archived alone): the
    # PNG bytes just staged beside it.
    files["report.html"] = lambda p: p.write_text(_html(report, {name: (p.parent / name).read_bytes() for name in figures}))
    files["results.json"] = lambda p: p.write_text(json.dumps(dict(results, figures=axes_of), indent=2, allow_nan=False,
                                                              default=str))
    write_outputs(out, files)
    results["figures"] = axes_of
    return results


def _html(markdown_text: str, images: dict[str, bytes]) -> str:
    """A self-contained HTML page of the report (tables, headings, code, and every figure
    embedded as a ``data:image/png;base64`` URI: no reference outside the page)."""
    import base64
    import html as html_lib

    body, in_table, in_code = [], False, False
    for line in markdown_text.splitlines():
        if line.startswith("```"):
            body.append("</pre>" if in_code else "<pre>")
            in_code = not in_code
            continue
        if in_code:
            body.append(html_lib.escape(line))
            continue
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            if all(set(c) <= {"-"} for c in cells):
                continue
            if not in_table:
                body.append("<table>")
                in_table = True
                body.append("<tr>" + "".join(f"<th>{html_lib.escape(c)}</th>" for c in cells) + "</tr>")
            else:
                body.append("<tr>" + "".join(f"<td>{html_lib.escape(c)}</td>" for c in cells) + "</tr>")
            continue
        if in_table:
            body.append("</table>")
            in_table = False
        if line.startswith("#"):
            level = len(line) - len(line.lstrip("#"))
            body.append(f"<h{level}>{html_lib.escape(line.lstrip('#').strip())}</h{level}>")
        elif line.startswith("!["):
            alt, src = line[2:].split("](", 1)
            name = src.rstrip(")")
            if name not in images:
                raise InternalError(f"the report shows {name}, which no figure drew")
            data = base64.b64encode(images[name]).decode("ascii")
            body.append(f'<p><img src="data:image/png;base64,{data}" alt="{html_lib.escape(alt)}" '
                        f'title="{html_lib.escape(name)}"></p>')
        elif line.strip():
            body.append(f"<p>{html_lib.escape(line)}</p>")
    if in_table:
        body.append("</table>")
    style = ("body{font-family:sans-serif;max-width:60em;margin:auto}table{border-collapse:collapse}"
             "td,th{border:1px solid #ccc;padding:2px 6px}")
    return ("<!DOCTYPE html><html><head><meta charset='utf-8'><title>oscarm report</title>"
            f"<style>{style}</style></head><body>\n" + "\n".join(body) + "\n</body></html>\n")
