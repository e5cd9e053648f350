"""oscarm: manipulators on oscillatory bases, from a parameterised URDF to compiled dynamics.

The data path, one subpackage a stage:

``oscarm.urdf``
    parameter files (TOML) and the parameterised xacro -> URDF -> Pinocchio model.
``oscarm.symbolic``
    Pinocchio's algorithms on CasADi symbols (M, nle, g, C, K, D, J, Jdot, ...) and their
    code generation into ``generated/<model>-<hash>/``.
``oscarm.runtime``
    the compiled dynamics called from Python with numpy arrays.
``oscarm.tuning``
    grey relational analysis of gain sweeps.

The shortest way from a parameter file to compiled dynamics is :func:`compile_model`.
"""

from oscarm.errors import OscarmError

__version__ = "0.1.0"

__all__ = ["OscarmError", "compile_model", "__version__"]


def compile_model(params=None, overrides=None, *, parametric=False, force=False):
    """Load a parameter file, generate (or reuse) its compiled code and load it.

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
    from oscarm.runtime import load
    from oscarm.symbolic import generate
    from oscarm.urdf import load_description

    description = load_description(params, overrides)
    return load(generate(description, parametric=parametric, force=force))
