"""Generate and build, cached: the symbolic stage's sources compiled by the runtime's builder.

The building layer. Like acados' template, generating the code, building it and loading it
are separate steps, each callable alone: :mod:`oscarm.symbolic` writes C sources,
:mod:`oscarm.runtime.build` compiles them (no CasADi or Pinocchio), :func:`oscarm.runtime.load`
and :func:`oscarm.runtime.load_closed_loop` load them. This module joins the first two under
one content hash, so a folder is built once and reused until an input changes:

- :func:`generate`: the dynamics of one model variant (``<model>-<baked|parametric>-<hash>``);
- :func:`generate_closed_loop`: the closed-loop kernel of one experiment structure
  (``<model>-loop-<hash>``), self-contained (it carries the dynamics its start state needs).

The hash covers the model's inputs (:func:`oscarm.symbolic.codegen.hash_inputs`), the
generator's sources and templates, and this machine's compiler, flags and resolved target
(:func:`oscarm.runtime.build.compiler_identity`); the manifest records all of them.

The order of a build: derive, write the sources, append to them the digest of the manifest
as far as it is known before compiling (:func:`oscarm.manifest.library_digest`: everything
but the checksums, the timing and the build record), compile, then write the manifest with
the checksums and seal it. The library thus answers for its manifest: a folder whose manifest
was edited, even re-sealed, is refused when loaded.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import oscarm.coordinates
import oscarm.experiment
import oscarm.manifest
from oscarm.checks import boolean, model_name
from oscarm.errors import InvalidValue, OscarmError
from oscarm.experiment import Experiment, check_experiment
from oscarm.manifest import FUNCTIONS, LIBRARY, MANIFEST_SCHEMA, SOURCE, library_digest
from oscarm.runtime.build import GeneratedModel, build_cached, compile_library, compiler_identity, finish_manifest, generated_root
from oscarm.symbolic.closed_loop import passive_coordinates, write_loop_sources
from oscarm.symbolic.codegen import append_manifest_digest, code_digest, generator_sha256, hash_inputs, write_sources
from oscarm.symbolic.derive import derive, derive_field_map
from oscarm.urdf.description import ModelDescription

#: Files of other layers whose content shapes a kernel's code: the layouts and file format
#: (oscarm.manifest), the experiment's constants such as the ZN rule (oscarm.experiment), the
#: paper's coordinate order (oscarm.coordinates, for the paper's printed model).
LOOP_SHARED_SOURCES = tuple(Path(m.__file__) for m in (oscarm.manifest, oscarm.experiment, oscarm.coordinates))


def _model_record(description: ModelDescription, symbolic) -> dict:
    """What every manifest says about the model (names, types, parameters in input order)."""
    pset = description.params
    return {
        "model": pset.name,
        "joint_names": list(description.joint_names),
        "joint_types": list(description.structure.coordinate_types),
        "task_axes": list(pset.task_axes),
        "parameter_names": list(symbolic.parameter_names),
        "parameter_kinds": {n: pset.parameters[n].kind for n in symbolic.parameter_names},
        "parameter_units": {n: pset.parameters[n].unit for n in symbolic.parameter_names},
    }


def generate(description: ModelDescription, *, parametric: bool = False, force: bool = False,
             root: str | Path | None = None) -> GeneratedModel:
    """Generate, compile and record one model variant's dynamics, or reuse an up-to-date build.

    Parameters
    ----------
    description : ModelDescription
        The checked model (:func:`oscarm.urdf.load_description`).
    parametric : bool, default False
        Build the parametric variant (parameters as input ``p``) instead of the baked one.
    force : bool, default False
        Rebuild even if a build with the same hash exists; mends a corrupt folder.
    root : str or Path, optional
        Parent folder of the generated folders (default:
        :func:`oscarm.runtime.build.generated_root`).

    Returns
    -------
    GeneratedModel

    Raises
    ------
    OscarmError
        If no C compiler is found, compilation fails, or an existing folder is corrupt and
        ``force`` is False.
    """
    def write(symbolic, tmp: Path) -> dict:
        return {"field_map": symbolic.field_map.describe() if symbolic.field_map else [],
                "functions": write_sources(symbolic.functions, tmp, units=2)}

    variant = "parametric" if parametric else "baked"
    return _generate(description, "dynamics", variant, parametric, {}, write, force, root)


def loop_variant(description: ModelDescription) -> str:
    """``"parametric"`` when every parameter enters the model affinely, else ``"baked"``.

    The parametric kernel takes the parameters at run time (one build for every value, ACCTC
    and Monte Carlo of model error); the baked one compiles them in, and serves any model,
    a rod's inertia m l^2/12 included.
    """
    return "parametric" if baked_reason(description) is None else "baked"


def baked_reason(description: ModelDescription) -> str | None:
    """Why the model has no parametric variant: the fields not affine in its parameters, as
    :func:`oscarm.symbolic.derive.derive_field_map` names them (None where every field is)."""
    try:
        derive_field_map(description)
    except OscarmError as exc:
        if "not affine" in str(exc):
            return str(exc).split("; the parametric variant")[0]
        raise
    return None


def generate_closed_loop(description: ModelDescription, experiment: Experiment, *, variant: str = "parametric",
                         reference_path: bool = False, force: bool = False,
                         root: str | Path | None = None) -> GeneratedModel:
    """Generate and compile the closed-loop kernel of an experiment's structure (cached).

    The kernel depends on the model's structure and on :meth:`Experiment.structural_key`;
    gains, parameter sets, references, disturbances and every other numeric option are
    run-time inputs, so one build serves a whole sweep. The folder is self-contained: it
    carries the ``K``, ``g``, ``tip`` and ``J`` the runtime needs for the start state, and
    every layout in its manifest (:func:`oscarm.runtime.load_closed_loop`).

    Parameters
    ----------
    description : ModelDescription
        The plant's model.
    experiment : Experiment
        Only its structural fields matter here (and, for a baked kernel, its model error).
    variant : {"parametric", "baked", "auto"}
        Parameters as run-time inputs, or compiled in (any model, the values and the
        controller's model error hashed); ``"auto"``: :func:`loop_variant`.
    reference_path : bool, default False
        Also compile CasADi's own generated step and the driver that runs it
        (``ClosedLoop.run(..., path="reference")``): the independent check of the emitted
        code, built only when asked for since it roughly doubles a real arm's build. A kernel
        with it is another folder (the flag is hashed).
    force : bool, default False
        Rebuild even if a kernel with the same hash exists.
    root : str or Path, optional
        Parent folder of the generated folders.

    Returns
    -------
    GeneratedModel
    """
    check_experiment(experiment)
    boolean(reference_path, "reference_path")
    experiment.check_base(description.params.base_joints)  # before anything is built
    if experiment.base_damping_gain > 0:
        passive = passive_coordinates(description, experiment)
        arm, m = description.nq - len(passive), len(description.params.task_axes)
        if not passive:
            raise InvalidValue("base_damping_gain damps a passive base through the arm's null space: it needs "
                               "--passive-base (passive_base = true) or [base] actuated = [false]")
        if arm <= m:
            raise InvalidValue(f"base_damping_gain acts through the null space of J*, which this arm lacks ({arm} arm "
                               f"coordinates for {m} task axes: J* is square)")
    if experiment.excitation_feedforward and not (experiment.cancel_spring or experiment.cancel_damper
                                                  or passive_coordinates(description, experiment)):
        raise InvalidValue("excitation_feedforward is cancelled with the spring and damper (cancel_spring, "
                           "cancel_damper) or enters a passive base's h_p: with neither, the controller would ignore it")
    if variant not in ("parametric", "baked", "auto"):
        raise InvalidValue(f"unknown kernel variant {variant!r} (parametric, baked or auto)")
    # Said by what a baked kernel refuses (ClosedLoop.require_parametric): why it is baked, from
    # the model alone, since a baked folder serves "baked" and "auto" requests alike.
    because = None if variant == "parametric" else baked_reason(description)
    if variant == "auto":
        variant = "parametric" if because is None else "baked"
    if because is None:
        because = "variant = 'baked' was asked for (the model is affine in its parameters: its parametric variant takes them)"
    parametric = variant == "parametric"
    experiment = experiment.resolve(description.params.task_axes, description.pinocchio_model().effortLimit)
    baked = {} if parametric else {"model_error": dict(experiment.model_error)}
    extra = {"variant": "closed-loop" if parametric else "closed-loop-baked", **baked,
             "closed_loop": experiment.structural_key(),
             "reference_path": reference_path,
             "initial": dict(description.params.initial),
             # The sea's response operators travel in the kernel's manifest (the code does not use them).
             "rao": {joint: {k: list(v) for k, v in table.items()} for joint, table in description.params.rao.items()},
             "closed_loop_sha256": generator_sha256(("closed_loop.py", "paper_estimate.py", "soa.py", "codegen.py"),
                                                    LOOP_SHARED_SOURCES)}
    return _generate(description, "closed-loop", "loop" if parametric else "loop-baked", parametric, extra,
                     lambda symbolic, tmp: {**write_loop_sources(symbolic, experiment, tmp, reference_path=reference_path),
                                            **({} if parametric else {"baked_because": because})},
                     force, root)


def _generate(description: ModelDescription, kind: str, label: str, parametric: bool, extra_inputs: dict, write,
              force: bool, root) -> GeneratedModel:
    """Hash the inputs, and unless a folder of that hash exists: derive, write the sources
    (``write(symbolic, tmp) -> manifest entries``), compile, record, publish atomically."""
    root = Path(root) if root is not None else generated_root()
    # The name becomes the folder's and its lock file's: "../x" would write outside the root.
    model = model_name(description.params.name)
    compiler = compiler_identity()
    inputs = {**hash_inputs(description, parametric), **compiler, **extra_inputs}
    digest = code_digest(inputs)

    def builder(tmp: Path) -> dict:
        started = time.perf_counter()
        symbolic = derive(description, parametric=parametric)
        entries = write(symbolic, tmp)
        # Everything the manifest says before the build, as JSON will store it; its digest is
        # compiled into the library, which then vouches for it (see the module docstring).
        signed = json.loads(json.dumps({
            "schema": MANIFEST_SCHEMA, "kind": kind, "variant": inputs["variant"], "parametric": parametric,
            "hash": digest, **_model_record(description, symbolic), "inputs": inputs, **entries,
        }))
        append_manifest_digest(tmp, library_digest(signed))
        build = compile_library(tmp, compiler)
        return finish_manifest(tmp, {**signed, "build": build}, (SOURCE, LIBRARY, FUNCTIONS), started)

    return build_cached(root, f"{model}-{label}-{digest}", digest, builder, force)
