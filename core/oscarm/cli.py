"""The ``oscarm`` command line: one verb per stage of the data path.

Errors are printed as one line, ``oscarm: error: <message>``, with exit status 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Sequence

import numpy as np

from oscarm.errors import OscarmError

#: Options that take a comma-separated vector, which may start with '-' (``--q -0.5,1,0``).
VECTOR_OPTIONS = ("--q", "--v")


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
        raise OscarmError(f"--{name} expects comma-separated numbers (got {text!r})") from None
    array = np.array(values)
    if not np.all(np.isfinite(array)):
        raise OscarmError(f"--{name} has non-finite entries ({text!r})")
    return array


def _description(args):
    from oscarm.urdf import load_description
    from oscarm.urdf.params import parse_assignments

    return load_description(args.params, parse_assignments(args.set))


def cmd_generate(args) -> int:
    from oscarm.symbolic import generate

    result = generate(_description(args), parametric=args.parametric, force=args.force)
    if args.json:
        print(json.dumps({"folder": str(result.folder), "hash": result.hash, "cache_hit": result.cache_hit}))
    else:
        print(result.folder)
        print(f"hash {result.hash}")
        print("cache hit" if result.cache_hit else "built")
    return 0


def cmd_eval(args) -> int:
    from oscarm.runtime import load
    from oscarm.symbolic import generate

    description = _description(args)
    nq = description.nq
    q = _vector(args.q, "q")
    v = _vector(args.v, "v") if args.v is not None else np.zeros(nq)
    for name, x in (("q", q), ("v", v)):
        if x.shape != (nq,):
            raise OscarmError(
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
        "tip_placement": terms["tip_placement"].tolist(),
    }
    if args.json:
        print(json.dumps(result))
        return 0
    np.set_printoptions(precision=6, suppress=True, linewidth=100)
    axes = ", ".join(description.params.task_axes)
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
        ("tip", f"tip(q) = H, task coordinates ({axes}) [m]"),
    ):
        print(f"{label}:\n{np.array(result[key])}")
    return 0


def cmd_clean(args) -> int:
    from oscarm.symbolic.codegen import clean, generated_root

    removed = clean()
    if args.json:
        print(json.dumps({"folder": str(generated_root()), "removed": [p.name for p in removed]}))
    else:
        print(f"removed {len(removed)} entr{'y' if len(removed) == 1 else 'ies'} from {generated_root()}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="oscarm",
        description="Manipulators on oscillatory bases: symbolic dynamics, compiled code, control.",
    )
    from oscarm import __version__

    parser.add_argument("--version", action="version", version=f"oscarm {__version__}")
    verbs = parser.add_subparsers(dest="verb", metavar="VERB", required=True)

    def model_options(p):
        p.add_argument("--params", metavar="FILE", help="parameter file (TOML); default: the built-in model")
        p.add_argument("--set", action="append", metavar="NAME=VALUE", help="override a parameter (repeatable)")
        p.add_argument("--json", action="store_true", help="print one JSON object")

    gen = verbs.add_parser("generate", help="generate and compile the model's code (or reuse it)")
    model_options(gen)
    gen.add_argument("--force", action="store_true", help="rebuild even if up to date (mends a corrupt folder)")
    gen.add_argument("--parametric", action="store_true", help="the parametric variant (parameters as input p)")
    gen.set_defaults(run=cmd_generate)

    ev = verbs.add_parser("eval", help="evaluate the compiled dynamics at one state")
    model_options(ev)
    ev.add_argument("--q", required=True, metavar="Q1,Q2,...", help="configuration, model order [m, rad]")
    ev.add_argument("--v", metavar="V1,V2,...", help="velocity, model order [m/s, rad/s]; default 0")
    ev.set_defaults(run=cmd_eval)

    cl = verbs.add_parser("clean", help="empty the generated-code folder")
    cl.add_argument("--json", action="store_true", help="print one JSON object")
    cl.set_defaults(run=cmd_clean)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``oscarm`` console script; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args = parser.parse_args(_join_vector_options(argv))
    try:
        return args.run(args)
    except OscarmError as exc:
        print(f"oscarm: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("oscarm: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
