"""Where a closed-loop step's operations go, per algorithm (issue 14, item 1; see BENCHMARKS.md).

No timing: operation counts of the CasADi expressions, after the common-subexpression
elimination the emitted C gets (``casadi.cse``), for the models of ``bench_real_arms``:

- **per algorithm**: the instructions of each dynamics function the step calls (``tip``,
  ``J``, ``Jdotv``, ``rnea``, ``aba``, ``M``, ``nle``; ``Jdot``, which it no longer calls, for
  comparison), alone; these are Pinocchio's own
  recursive algorithms evaluated on CasADi symbols, so their counts are Pinocchio's operation
  counts for this model, less what CasADi folds (products by constant zeros and ones);
- **the step**: continuous-mode exact CCTC (the controller in each of the four RK4 stages) and
  sampled mode (the controller once), as built for the kernel, against the sum of its parts
  counted alone: the difference is what the step shares between its calls (the controller's
  kinematics and the plant's at the same state), or repeats;
- **by kind**: multiplications, additions, divisions, sines and cosines, and the rest.

Usage: ``python benchmarks/bench_ops.py [--json FILE]`` (about a minute; builds nothing).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import casadi as ca

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_real_arms import models  # noqa: E402

#: The functions a closed-loop step calls (exact CCTC, J+ of Eq. 13), and Jdot, which it did
#: before Jdotv (Jdot v as the tip's bias acceleration).
PARTS = ("tip", "J", "Jdot", "Jdotv", "rnea", "aba", "M", "nle")
KINDS = {"mul": (ca.OP_MUL,), "add/sub": (ca.OP_ADD, ca.OP_SUB, ca.OP_NEG), "div": (ca.OP_DIV,),
         "sin/cos": (ca.OP_SIN, ca.OP_COS), "sqrt": (ca.OP_SQRT,)}
#: Instructions that move values rather than compute them.
MOVES = (ca.OP_INPUT, ca.OP_OUTPUT, ca.OP_CONST, ca.OP_PARAMETER)


def counts(fn: ca.Function) -> dict:
    """Operations of ``fn`` after CSE, by kind (``total`` excludes inputs, outputs and constants)."""
    ins = fn.sx_in()
    fn = ca.Function("f", ins, ca.cse(fn.call(ins)))
    ids = [fn.instruction_id(k) for k in range(fn.n_instructions())]
    out = {kind: sum(i in ops for i in ids) for kind, ops in KINDS.items()}
    out["total"] = sum(i not in MOVES for i in ids)
    out["other"] = out["total"] - sum(out[k] for k in KINDS)
    return out


def model_counts(params: Path | None) -> dict:
    from oscarm.experiment import Experiment
    from oscarm.symbolic.closed_loop import build_loop
    from oscarm.symbolic.derive import derive
    from oscarm.urdf import load_description

    description = load_description(params)
    symbolic = derive(description, parametric=False)
    functions = symbolic.functions
    parts = {name: counts(functions[name]) for name in PARTS if name in functions}
    steps = {}
    for mode in ("continuous", "sampled"):
        steps[mode] = counts(build_loop(symbolic, Experiment(mode=mode))["step"])
    # What the step would cost if nothing were shared between its calls: per RK4 stage the
    # controller (tip, J, Jdotv, and rnea, or M and nle where a model has no rnea) and the plant
    # (aba, or M and nle: a model with mimic joints solves M qdd = tau - nle, the solve not
    # counted), plus the true tip for the observation.
    total = {name: c["total"] for name, c in parts.items()}
    inverse = total["rnea"] if "rnea" in total else total["M"] + total["nle"]
    controller = total["tip"] + total["J"] + total["Jdotv"] + inverse
    plant = total["aba"] if "aba" in total else total["M"] + total["nle"]
    alone = {"continuous": 4 * (controller + plant) + total["tip"],
             "sampled": controller + 4 * plant + total["tip"]}
    return {"nq": description.nq, "parts": parts, "step": steps, "sum_of_parts": alone}


def run() -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        return {name: model_counts(params) for name, params in models(Path(tmp))}


def markdown(r: dict) -> str:
    names = list(r)
    lines = ["| operations (after CSE) | " + " | ".join(f"{n} (nq = {r[n]['nq']})" for n in names) + " |",
             "|---|" + "---:|" * len(names)]
    for part in PARTS:
        lines.append(f"| `{part}` alone | " + " | ".join(f"{r[n]['parts'][part]['total']:,}" if part in r[n]["parts"]
                                                         else "–" for n in names) + " |")
    for mode in ("continuous", "sampled"):
        lines.append(f"| step, {mode}: sum of its calls counted alone | "
                     + " | ".join(f"{r[n]['sum_of_parts'][mode]:,}" for n in names) + " |")
        built = [(r[n]["step"][mode]["total"], r[n]["sum_of_parts"][mode]) for n in names]
        lines.append(f"| step, {mode}: as built (shared by CSE) | "
                     + " | ".join(f"{b:,} ({b / alone:.0%})" for b, alone in built) + " |")
    for kind in (*KINDS, "other"):
        lines.append(f"| continuous step: {kind} | "
                     + " | ".join(f"{r[n]['step']['continuous'][kind]:,}" for n in names) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--json", metavar="FILE")
    args = parser.parse_args()
    result = run()
    print(markdown(result))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
