"""How long a closed-loop kernel takes to compile, and what makes it shorter.

For each model, the kernel of one experiment is generated twice, with and without the reference
path (CasADi's own C of the step, ``reference_path=True``), each into a fresh generated folder,
and its source compiled three ways with the kernel's compiler and flags
(:func:`oscarm.runtime.build.compile_library`): the source *with* the reference path as one
unit (what every kernel was before), the source *without* it as one unit, and without it as
the two units it declares, at once (what a kernel is now). Each compilation runs in a fresh
folder; the times are wall-clock seconds on this machine's cores, one sample each (compiling is
seconds to minutes long: the noise is a few per cent).

Models: the default 2R (nq = 3), the UR5 on its slider (7, ``tests/fixtures/ur5.toml``) and the
Panda on the ship's heave-pitch-roll deck, 6-D task, passive base, told the sea (11,
:data:`oscarm.urdf.params.SHIP_DECK_PARAMS`, the experiment of :mod:`oscarm.ship_deck`).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

FIXTURES = Path(__file__).resolve().parents[1] / "tests" / "fixtures"


def _cases():
    from oscarm.experiment import Experiment
    from oscarm.ship_deck import ship_deck_experiment
    from oscarm.urdf.params import SHIP_DECK_PARAMS

    return [("2R (default), sampled", None, Experiment()),
            ("UR5 (nq = 7), continuous", FIXTURES / "ur5.toml", Experiment(mode="continuous")),
            ("Panda on a ship's deck (nq = 11), sampled, 6-D", SHIP_DECK_PARAMS, ship_deck_experiment())]


def _compile(source: str, units: int) -> float:
    from oscarm.runtime.build import compile_library

    with tempfile.TemporaryDirectory() as tmp:
        body = source[source.index("\n") + 1:] if source.startswith("#define OSCARM_UNITS") else source
        head = f"#define OSCARM_UNITS {units}\n" if units > 1 else "/* one unit */\n"
        (Path(tmp) / "oscarm_model.c").write_text(head + body)
        build = compile_library(Path(tmp))
        assert build["units"] == units
        return build["seconds"]


def run() -> dict:
    from oscarm.generation import generate_closed_loop
    from oscarm.urdf import load_description

    out = {}
    for label, params, experiment in _cases():
        description = load_description(params)
        row = {}
        for reference in (True, False):
            with tempfile.TemporaryDirectory() as root:
                kernel = generate_closed_loop(description, experiment, variant="auto", reference_path=reference,
                                              root=root)
                source = (kernel.folder / "oscarm_model.c").read_text()
            key = "with" if reference else "without"
            row[f"lines_{key}"] = source.count("\n")
            row[f"one_unit_{key}_s"] = _compile(source, 1)
            if not reference:
                row["two_units_s"] = _compile(source, 2)
        out[label] = row
    return out


def markdown(results: dict) -> str:
    head = "| kernel | C lines with / without the reference path | one unit, with (before) | one unit, without | " \
           "two units at once, without (now) | now / before |"
    lines = [head, "|---|---:|---:|---:|---:|---:|"]
    for label, r in results.items():
        lines.append(f"| {label} | {r['lines_with'] / 1e3:.1f}k / {r['lines_without'] / 1e3:.1f}k | "
                     f"{r['one_unit_with_s']:.1f} s | {r['one_unit_without_s']:.1f} s | {r['two_units_s']:.1f} s | "
                     f"{r['two_units_s'] / r['one_unit_with_s']:.2f} |")
    return "\n".join(lines)
