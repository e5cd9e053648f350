"""Code generation: symbolic Functions -> C sources and the inputs that determine them.

:func:`write_sources` writes one C file for a set of casadi Functions: CasADi's own generated
code for each (the reference), the same functions emitted in structure-of-arrays layout by
:mod:`oscarm.symbolic.soa` (8 states per vector), the batch drivers over both, and any extra C
(the closed-loop drivers). The fixed parts of that C are template files beside this module
(``templates/*.c``, ``*.h``), filled by :func:`render`.

:func:`hash_inputs` lists everything of the model and of this generator that determines the
code (the xacro and the files it includes, the expanded URDF and parameter values for the baked
variant, the parameter names and kinds, the bridge, CasADi and Pinocchio versions, the
generator's own sources and templates); :func:`code_digest` hashes it. Compiling the sources
and keeping the folders is the runtime's job (:mod:`oscarm.runtime.build`), which needs no
CasADi or Pinocchio; the building layer (:mod:`oscarm.generation`) joins the two.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from pathlib import Path
from typing import Iterable, Mapping

import casadi as ca

import oscarm.manifest
import oscarm.urdf.description as description_module
from oscarm.errors import InternalError, OscarmError
from oscarm.manifest import DIGEST_SYMBOL, FUNCTIONS, SOURCE, UNITS_MACRO, sha256_json, unit_part
from oscarm.symbolic import _bridge
from oscarm.symbolic.soa import emit_soa
from oscarm.urdf.description import ModelDescription

SYMBOL_PREFIX = "oscarm_"
TEMPLATES = Path(__file__).resolve().parent / "templates"
_FIELD = re.compile(r"@([A-Z][A-Z0-9_]*)@")
_HEX64 = re.compile(r"[0-9a-f]{64}\Z")


def render(template: str, **fields) -> str:
    """The template file ``templates/<template>`` with every ``@NAME@`` replaced by ``fields[NAME]``.

    Raises
    ------
    OscarmError
        If the template names a field that is not given, or a given field is not in it (a
        template and its generator out of step).
    """
    text = (TEMPLATES / template).read_text()
    wanted = set(_FIELD.findall(text))
    given = set(fields)
    if wanted != given:
        raise OscarmError(f"template {template}: fields {sorted(wanted - given)} not given, {sorted(given - wanted)} unused")
    return _FIELD.sub(lambda match: str(fields[match.group(1)]), text)


def generator_sha256(modules: Iterable[str], shared: Iterable[Path] = ()) -> str:
    """SHA-256 of the generator: its modules (file names beside this one), every template, and
    the ``shared`` files of other layers whose content shapes the code (layouts, constants)."""
    here = Path(__file__).resolve().parent
    digest = hashlib.sha256()
    for path in [*(here / m for m in modules), *sorted(TEMPLATES.iterdir()), *shared]:
        if path.is_file():
            digest.update(path.name.encode())
            digest.update(path.read_bytes())
    return digest.hexdigest()


def hash_inputs(description: ModelDescription, parametric: bool) -> dict:
    """Everything of the model and the generator that determines the code, as a JSON-able dict.

    The compiler is not here: the building layer adds :func:`oscarm.runtime.build.compiler_identity`.
    """
    import pinocchio

    pset = description.params
    inputs = {
        "variant": "parametric" if parametric else "baked",
        "xacro": str(pset.xacro),
        # The included files too: the parametric variant is reused across parameter values, so
        # the expanded URDF cannot stand for the xacro's structure.
        "xacro_sha256": _sha256_files([pset.xacro, *description.xacro_includes]),
        "base": {"joints": list(pset.base_joints), "actuated": list(pset.base_actuated), "excited": pset.base_excited},
        "tip_frame": pset.tip_frame,
        "task_axes": list(pset.task_axes),
        "gravity": {"parameter": pset.gravity_parameter, "direction": list(pset.gravity_direction)},
        "springs": pset.springs,
        "dampers": pset.dampers,
        "locked": pset.locked,
        "urdf_inertia": pset.urdf_inertia,  # a repair changes the URDF after the xacro's hash
        "parameters": {
            n: {"value": p.value, "unit": p.unit, "kind": p.kind, "source": p.source}
            for n, p in pset.parameters.items()
        },
        "bridge_version": _bridge.BRIDGE_VERSION,
        "casadi_version": ca.__version__,
        "pinocchio_version": pinocchio.__version__,
        # The model description module too: it decides what Pinocchio reads (continuous joints'
        # limits, the rotation residue read as 0), so what the code computes.
        "oscarm_codegen_sha256": generator_sha256(("codegen.py", "derive.py", "soa.py"),
                                                  (Path(oscarm.manifest.__file__), Path(description_module.__file__))),
    }
    if not parametric:
        inputs["urdf_sha256"] = hashlib.sha256(_without_comments(description.urdf_xml).encode()).hexdigest()
    return inputs


def _without_comments(xml: str) -> str:
    """The URDF without what cannot change the dynamics but can name a place on this disk: XML
    comments (xacro writes the xacro's absolute path into one) and the visual and collision
    geometry (mesh files, often found through $(find ...))."""
    xml = re.sub(r"<!--.*?-->", "", xml, flags=re.S)
    return re.sub(r"<(visual|collision)\b.*?</\1>", "", xml, flags=re.S)


def _sha256_files(paths) -> str:
    digest = hashlib.sha256()
    for path in paths:
        try:
            digest.update(Path(path).read_bytes())
        except OSError as exc:
            raise OscarmError(f"cannot read {path} for the model hash: {exc.strerror}") from None
    return digest.hexdigest()


def code_digest(inputs: Mapping) -> str:
    """The 16-hex-digit content hash of :func:`hash_inputs` (plus whatever the caller added)."""
    hashed = dict(inputs)
    if hashed["variant"] in ("parametric", "closed-loop"):
        # The code of a parametric build does not depend on the values, only the defaults
        # recorded in the manifest do: one build serves every parameter set. Whoever built the
        # folder first left their values as its defaults; callers pass their own (compile_model
        # and Simulator do).
        hashed["parameters"] = {n: {k: v for k, v in p.items() if k != "value"} for n, p in hashed["parameters"].items()}
    hashed.pop("xacro")  # the path is provenance; its content is hashed
    return sha256_json(hashed)[:16]


def _shape(sx: ca.SX) -> list[int]:
    return [int(sx.size1()), int(sx.size2())]


def write_sources(functions: Mapping[str, ca.Function], folder: Path, *, batch: Iterable[str] | None = None,
                  casadi: Iterable[str] | None = None, emitted: Iterable[str] | None = None, extra_c: str = "",
                  units: int = 1) -> dict:
    """Write the C source and the serialized Functions into ``folder``; return the function table.

    Each function ``F`` becomes the C symbol ``oscarm_F`` whose outputs are the *row-major*
    flattening of the natural outputs (CasADi stores column-major; transposing first makes the
    memory match numpy's C order).

    Parameters
    ----------
    functions : mapping of str to casadi.Function
        The functions, by name.
    folder : Path
        Where ``oscarm_model.c`` and ``functions.json`` are written.
    batch : iterable of str, optional
        The functions callable from Python (:class:`oscarm.runtime.CompiledModel`): each gets
        an entry in the batch drivers and the returned table (and the 8-lane emitted version
        where ``emitted`` has it). Default: all. The closed-loop step is driven by the loop
        drivers alone.
    casadi : iterable of str, optional
        The functions CasADi's own C is generated for (the reference path). Default: all; it
        must include ``batch``. The closed-loop step's is built only when asked for.
    emitted : iterable of str, optional
        The batch functions that get the 8-lane emitted version (the fast batch path). Default:
        all of ``batch``; the others' batches run CasADi's code one state at a time (a
        closed-loop kernel's start-state functions, called once per run: their vector code
        would be a fifth of a real arm's build).
    extra_c : str
        C appended to the same file (the closed-loop drivers), guarded by unit
        (:func:`oscarm.manifest.unit_part`) where ``units > 1``.
    units : int, default 1
        The compilation units the file declares on its first line: with 2 or more, CasADi's
        code is unit 0, the emitted functions and the batch drivers unit 1, and ``extra_c``
        spreads its own parts.

    Returns
    -------
    dict
        The manifest's function table: name -> symbol, batch index, input and output shapes.
    """
    batch = list(functions) if batch is None else list(batch)
    casadi = list(functions) if casadi is None else list(casadi)
    emitted = list(batch) if emitted is None else list(emitted)
    if set(batch) - set(casadi):
        raise InternalError(f"the batch functions {sorted(set(batch) - set(casadi))} need CasADi's code too")
    if set(emitted) - set(batch):
        raise InternalError(f"the emitted functions {sorted(set(emitted) - set(batch))} are not batch functions")
    cg = ca.CodeGenerator(SOURCE, {"with_header": False, "verbose": False})
    table = {}
    row_majors = {}
    for name, fn in functions.items():
        ins = fn.sx_in()
        outs = fn.call(ins)
        # Pinocchio's algorithms, run separately, repeat subexpressions (sin q_i, placements);
        # common-subexpression elimination merges them before CasADi writes the C.
        flat = ca.cse([ca.vec(ca.densify(o).T) for o in outs])
        # The compiled code calls the parameter vector plain "p"; its order is in the manifest.
        in_names = ["p" if n.startswith("p(") else n for n in fn.name_in()]
        row_major = ca.Function(SYMBOL_PREFIX + name, ins, flat, in_names, fn.name_out())
        if name in casadi:
            cg.add(row_major)
        row_majors[name] = row_major
        if name in batch:
            table[name] = {
                "symbol": SYMBOL_PREFIX + name,
                "index": batch.index(name),
                "fast": name in emitted,
                "inputs": [{"name": n, "shape": _shape(x)} for n, x in zip(in_names, ins)],
                "outputs": [{"name": n, "shape": _shape(x)} for n, x in zip(fn.name_out(), outs)],
            }
    cg.generate(str(folder) + os.sep)
    # The emitted code and the batch drivers need of CasADi's code only its types and the
    # functions' names: declared here, they compile in a unit of their own.
    declared = "".join(
        f"CASADI_SYMBOL_EXPORT int {SYMBOL_PREFIX}{n}(const casadi_real** arg, casadi_real** res, casadi_int* iw, "
        f"casadi_real* w, int mem);\nCASADI_SYMBOL_EXPORT int {SYMBOL_PREFIX}{n}_work(casadi_int *sz_arg, "
        f"casadi_int* sz_res, casadi_int *sz_iw, casadi_int *sz_w);\n" for n in batch)
    soa, sizes = [render("unit_prelude.h"), declared, render("vector_math.h")], []
    for n in batch:
        if n in emitted:
            soa.append(emit_soa(row_majors[n], f"{SYMBOL_PREFIX}{n}_soa8", 8).source)
        ins = [i["shape"][0] * i["shape"][1] for i in table[n]["inputs"]] or [0]
        outs = [o["shape"][0] * o["shape"][1] for o in table[n]["outputs"]] or [0]
        sizes.append(f"static const int oscarm_in_sizes_{n}[] = {{{', '.join(map(str, ins))}}};")
        sizes.append(f"static const int oscarm_out_sizes_{n}[] = {{{', '.join(map(str, outs))}}};")
    drivers = render(
        "batch.c",
        EVAL=", ".join(SYMBOL_PREFIX + n for n in batch),
        WORK=", ".join(f"{SYMBOL_PREFIX}{n}_work" for n in batch),
        SOA=", ".join(f"{SYMBOL_PREFIX}{n}_soa8" if n in emitted else "0" for n in batch),
        NIN=", ".join(str(len(table[n]["inputs"])) for n in batch),
        NOUT=", ".join(str(len(table[n]["outputs"])) for n in batch),
        SIZES="\n".join(sizes),
        INSZ=", ".join(f"oscarm_in_sizes_{n}" for n in batch),
        OUTSZ=", ".join(f"oscarm_out_sizes_{n}" for n in batch),
    )
    casadi_code, emitted_code = (folder / SOURCE).read_text(), "".join(soa) + drivers
    with open(folder / SOURCE, "w") as fh:
        if units > 1:  # CasADi's code in unit 0, the emitted functions and the drivers in unit 1
            fh.write(f"#define {UNITS_MACRO} {units}\n")
            casadi_code, emitted_code = unit_part(casadi_code, 0), unit_part(emitted_code, 1)
        fh.write(casadi_code)
        fh.write(emitted_code)
        fh.write(extra_c)
    (folder / FUNCTIONS).write_text(json.dumps({n: f.serialize() for n, f in functions.items()}))
    return table


def append_manifest_digest(folder: Path, digest: str) -> None:
    """Append to ``folder/oscarm_model.c`` the C function that returns the manifest's digest.

    ``const char* oscarm_manifest_digest(void)`` (:data:`oscarm.manifest.DIGEST_SYMBOL`)
    returns ``digest``, the 64 hex digits of :func:`oscarm.manifest.library_digest`: the
    building layer appends it after the sources are written and before they are compiled, when
    all of the manifest but its checksums, timing and build record is known. It is a step apart
    from :func:`write_sources` because the function table that returns is part of what is
    digested.

    Parameters
    ----------
    folder : Path
        A folder holding the written source.
    digest : str
        Lower-case hex SHA-256.
    """
    if not _HEX64.match(digest):
        raise InternalError(f"a manifest digest must be 64 lower-case hex digits, not {digest!r}")
    with open(folder / SOURCE, "a") as fh:
        fh.write(unit_part(
            f"/* The digest of the manifest this library was generated for (oscarm.manifest.library_digest):\n"
            f"   the runtime refuses the folder when its manifest.json no longer matches it. */\n"
            f"CASADI_SYMBOL_EXPORT const char* {DIGEST_SYMBOL}(void) {{ return \"{digest}\"; }}", 0))
