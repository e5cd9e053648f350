"""The extended study (``oscarm reproduce --extended``, ``examples/ship_deck.py``): a Panda on a
ship's deck, beyond the paper.

A Panda (example-robot-data, with its hand) is bolted to a deck on a passive heave-pitch-roll
spring base (``urdf/params/panda_on_deck.toml``) and holds a 6-D tool pose (x, y, z, rx, ry,
rz: step 0) under a seeded JONSWAP sea arriving at an angle to the deck, told the deck's anchor
motion (``excitation_feedforward``, a motion reference unit) and with null-space damping of the
arm's self-motion. It runs twice, without and with base damping through the null space of J*
(README, "A passive base"), and reports the tracking errors, the deck's motion and the arm's
effort of both.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from oscarm.coordinates import ROTATION_AXES, split_task_axes
from oscarm.experiment import Experiment, Gains
from oscarm.simulation import Simulator
from oscarm.urdf.params import SHIP_DECK_PARAMS

#: The sea, the task and the two runs (base damping gain K_B, 1/s) of the study.
SEA = dict(disturbance="sea", sea_spectrum="jonswap", sea_Hs=0.1, sea_Tp=4.0, sea_seed=1, sea_heading=0.5)
BASE_DAMPING = {"without base damping": 0.0, "with base damping (K_B = 0.5 1/s)": 0.5}
NULL_SPACE_GAIN = 5.0
GAINS = (40.0, 10.0, 0.0)


def ship_deck_experiment(horizon: float = 10.0, base_damping_gain: float = 0.0) -> Experiment:
    """The study's experiment: hold the start pose (step 0 on all six axes) for ``horizon``
    seconds under the sea, passive base, told the sea, null-space damping K_n = 5 1/s."""
    return Experiment(horizon=horizon, passive_base=True, step=(0.0,) * 6, null_space_gain=NULL_SPACE_GAIN,
                      base_damping_gain=base_damping_gain, excitation_feedforward=True, **SEA)


def run_ship_deck(horizon: float = 10.0, params: str | Path = SHIP_DECK_PARAMS, progress=None,
                  cases: tuple[str, ...] | None = None) -> dict:
    """Run the cases (default both of :data:`BASE_DAMPING`); returns
    ``{"runs": {label: SimulationResult}, "summary": {label: dict}, ...}``.

    The summary holds, per case, the largest position error (m) and orientation error (rad)
    over the run, the deck's RMS motion per base joint (m, rad) and the arm's RMS effort per
    joint (N m; N on the finger). ``params``: another model with a six-axis task and a passive
    base (the tests use a small one).
    """
    say = progress or (lambda message: None)
    runs, summary = {}, {}
    base = ship_deck_experiment(horizon)
    for label in cases or tuple(BASE_DAMPING):
        kb = BASE_DAMPING[label]
        say(f"ship deck: {label}")
        sim = Simulator(replace(base, base_damping_gain=kb), params)
        result = sim.run(Gains.of(*GAINS, m=len(sim.task_axes)))
        runs[label] = result
        e = result.e[0]
        position, rotation = (list(rows) for rows in split_task_axes(result.task_axes))
        metrics = result.summary()
        summary[label] = {
            "diverged": metrics["diverged"], "diverged_reason": metrics["diverged_reason"],
            "max_position_error": float(np.nanmax(np.abs(e[:, position]))) if not metrics["diverged"] else None,
            "max_orientation_error": float(np.nanmax(np.abs(e[:, rotation]))) if not metrics["diverged"] else None,
            "base_rms": metrics["base_rms"],
            "effort_rms": {j: x for j, x in metrics["effort_rms"].items() if j not in result.provenance["base_joints"]},
            "kernel_hash": result.provenance["kernel_hash"],
        }
    return {"runs": runs, "summary": summary, "experiment": base, "sea": dict(SEA)}


#: The study's figures and their captions.
FIGURES = {"ship_deck_errors.png": "tool-pose errors (log(R_d R^T) on rx, ry, rz)",
           "ship_deck_base.png": "the deck's motion from static equilibrium",
           "ship_deck_effort.png": "the arm's RMS effort per joint"}


def ship_deck_figures(runs: dict) -> dict:
    """Writers of the study's figures (:data:`FIGURES`), ``{file name: f(path)}``: the
    tracking errors, the deck's motion and the arm's effort of both cases."""

    def plot():
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        return plt

    labels = list(runs)
    first = runs[labels[0]]
    t = first.t
    joints = list(first.provenance["base_joints"])

    def errors(path):
        plt = plot()
        fig, axes = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
        for label, style in zip(labels, ("-", "--")):
            r = runs[label]
            for a, axis in enumerate(r.task_axes):
                rotational = axis in ROTATION_AXES
                ax = axes[1] if rotational else axes[0]
                ax.plot(t, r.e[0, :, a] * (1e3 if rotational else 1e6), style, lw=0.8, label=f"{axis}, {label}")
        axes[0].set_ylabel("position error [µm]")
        axes[1].set_ylabel("orientation error [mrad]")
        axes[1].set_xlabel("time [s]")
        for ax in axes:
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=6, ncol=2)
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)

    def base(path):
        plt = plot()
        fig, axes = plt.subplots(len(joints), 1, figsize=(7, 2.2 * len(joints)), sharex=True, squeeze=False)
        axes = axes[:, 0]
        for k, joint in enumerate(joints):
            unit = first.provenance["base_units"][joint]
            for label, style in zip(labels, ("-", "--")):
                axes[k].plot(t, runs[label].base[0].reshape(len(t), -1)[:, k] * 1e3, style, lw=0.8, label=label)
            axes[k].set_ylabel(f"{joint} [m{unit}]")
            axes[k].grid(True, alpha=0.3)
        axes[0].legend(fontsize=7)
        axes[-1].set_xlabel("time [s]")
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)

    def effort(path):
        plt = plot()
        arm = [j for j in first.joint_names if j not in joints]
        fig, ax = plt.subplots(figsize=(7, 3.2))
        width = 0.8 / len(labels)  # one bar per case and joint
        for n, label in enumerate(labels):
            rms = [runs[label].summary()["effort_rms"][j] or 0.0 for j in arm]
            ax.bar(np.arange(len(arm)) + n * width, rms, width, label=label)
        ax.set_xticks(np.arange(len(arm)) + width * (len(labels) - 1) / 2)
        ax.set_xticklabels([j.replace("panda_", "") for j in arm], rotation=30, fontsize=7)
        ax.set_ylabel("RMS effort [N m; N]")
        ax.grid(True, axis="y", alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)

    return dict(zip(FIGURES, (errors, base, effort)))


def ship_deck_markdown(study: dict) -> list[str]:
    """The report's section on the study (Markdown lines)."""
    rows = []
    for label, s in study["summary"].items():
        if s["diverged"]:
            rows.append(f"| {label} | diverged ({s['diverged_reason']}) | | | |")
            continue
        base = ", ".join(f"{j} {v * 1e3:.2f}" for j, v in s["base_rms"].items())
        effort = ", ".join(f"{j.replace('panda_', '')} {v:.2f}" for j, v in s["effort_rms"].items() if v and v > 0.05)
        rows.append(f"| {label} | {s['max_position_error'] * 1e6:.1f} | {s['max_orientation_error'] * 1e3:.3f} | "
                    f"{base} | {effort} |")
    sea = study["sea"]
    e = study["experiment"]
    lines = [
        "## Beyond the paper: a Panda on a ship's deck", "",
        f"A Panda (example-robot-data, with its hand) on a passive heave-pitch-roll spring deck holds a 6-D tool "
        f"pose for {e.horizon:g} s under a seeded {sea['sea_spectrum'].upper()} sea (Hs = {sea['sea_Hs']:g} m, "
        f"Tp = {sea['sea_Tp']:g} s, seed {sea['sea_seed']}, heading {sea['sea_heading']:g} rad; the anchor moves "
        "with the water, RAOs 1). CCTC through the coupling Jacobian J* commands the arm alone, told the deck's "
        f"anchor motion (excitation_feedforward) and with null-space damping K_n = {e.null_space_gain:g} 1/s; "
        "the two runs differ in base damping through the null space of J*.", "",
        "| case | max position error [µm] | max orientation error [mrad] | deck RMS [mm, mrad] | arm RMS effort [N m] |",
        "|---|---|---|---|---|", *rows, "",
        *_comparison(study["summary"]), "",
        *(f"![{caption}]({name})" for name, caption in FIGURES.items()), "",
    ]
    return lines


def _comparison(summary: dict) -> list[str]:
    """What base damping changed, in numbers (nothing when a case diverged)."""
    if len(summary) < 2:
        return ["One case only (a quick report): no comparison of base damping."]
    without, with_damping = (summary[label] for label in BASE_DAMPING)
    if without["diverged"] or with_damping["diverged"]:
        return ["A case diverged: no comparison."]
    ratios = {joint: with_damping["base_rms"][joint] / value - 1 for joint, value in without["base_rms"].items() if value}
    change = ", ".join(f"{joint} {100 * r:+.1f} %" for joint, r in ratios.items())
    if max(abs(r) for r in ratios.values()) < 0.05:
        why = ("under 5 % on every joint: the arm's self-motion (one elbow direction and the finger) moves too "
               "little mass to fight a deck the sea drives through stiff springs; the arm holds the pose, the deck "
               "goes where the sea takes it")
    else:
        why = "see the deck's motion below"
    return [f"Base damping changed the deck's RMS motion by {change}: {why}."]
