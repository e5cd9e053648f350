"""oscarm: manipulators on oscillatory bases, from a parameterised URDF to compiled control.

The data path, one subpackage a stage, each importing only the stages before it and the
neutral modules (:mod:`oscarm.errors`, :mod:`oscarm.manifest`, :mod:`oscarm.experiment`,
:mod:`oscarm.records`, :mod:`oscarm.machine`):

``oscarm.urdf``
    parameter files (TOML) and the parameterised xacro -> URDF -> Pinocchio model.
``oscarm.symbolic``
    Pinocchio's algorithms on CasADi symbols (M, nle, g, C, K, D, J, Jdot, ...), the closed
    loop as one CasADi Function, and the C sources generated from them.
``oscarm.runtime``
    the compiled code from Python with numpy: the dynamics, the closed-loop kernels, the
    compiler (no CasADi, no Pinocchio).
``oscarm.tuning``
    grey relational analysis of gain sweeps, the Fig. 7 modification process, searches.

The building layer joins them: :func:`generate` and :func:`generate_closed_loop`
(:mod:`oscarm.generation`), :class:`Simulator` and :func:`simulate` (:mod:`oscarm.simulation`),
:func:`compile_model` below, and the report (:mod:`oscarm.report`). Those names are imported
on first use, so ``import oscarm.runtime`` on a machine without CasADi or Pinocchio works.
"""

from oscarm.errors import FileProblem, InternalError, InvalidType, InvalidValue, MissingFile, OscarmError, OscarmWarning

#: The package version (the one place it is written; pyproject.toml reads it from here).
__version__ = "0.1.0"

__all__ = ["FileProblem", "InternalError", "InvalidType", "InvalidValue", "MissingFile", "OscarmError", "OscarmWarning",
           "Simulator", "__version__", "compile_model", "generate", "generate_closed_loop", "simulate"]

_LAZY = {
    "generate": "oscarm.generation",
    "generate_closed_loop": "oscarm.generation",
    "Simulator": "oscarm.simulation",
    "simulate": "oscarm.simulation",
}


#: The stages, imported on first use as attributes too (``oscarm.urdf.load_description``).
_SUBPACKAGES = ("urdf", "symbolic", "runtime", "tuning")


def __getattr__(name: str):
    import importlib

    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    if name in _SUBPACKAGES:
        return importlib.import_module(f"oscarm.{name}")
    raise AttributeError(f"module 'oscarm' has no attribute {name!r}")


def compile_model(params=None, overrides=None, *, parametric: bool = False, force: bool = False):
    """Load a parameter file, generate (or reuse) its compiled dynamics and load them.

    Parameters
    ----------
    params : str or path-like, optional
        Parameter file (TOML). Defaults to the built-in model, ``urdf/params/default.toml``.
    overrides : mapping of str to float, optional
        Parameter values that replace the file's (the ``--set NAME=VALUE`` of the CLI).
    parametric : bool, default False
        Generate the parametric variant (parameters as a run-time input ``p``) instead of the
        variant with the parameter values baked in.
    force : bool, default False
        Rebuild even if an up-to-date build exists (mends a corrupt one).

    Returns
    -------
    oscarm.runtime.CompiledModel
    """
    from oscarm.checks import boolean
    from oscarm.generation import generate
    from oscarm.runtime import load
    from oscarm.urdf import load_description

    boolean(parametric, "parametric")
    boolean(force, "force")

    description = load_description(params, overrides)
    model = load(generate(description, parametric=parametric, force=force))
    if parametric:
        # The folder is shared by every parameter set; its defaults are this request's values.
        model.default_parameters = description.params.vector()
    return model
