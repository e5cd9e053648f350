"""Stage 2 of the data path: symbolic dynamics and their code generation.

:func:`derive` runs Pinocchio's algorithms on CasADi symbols (through the compiled bridge) and
returns named casadi Functions; :func:`generate` turns them into C, compiles a shared library
into ``generated/<model>-<variant>-<hash>/`` and records a manifest.
"""

from oscarm.symbolic.derive import SIGNATURES, FieldMap, SymbolicModel, derive, derive_field_map

__all__ = ["SIGNATURES", "FieldMap", "SymbolicModel", "derive", "derive_field_map"]
from oscarm.symbolic.codegen import GeneratedModel, clean, generate, generated_root

__all__ += ["GeneratedModel", "clean", "generate", "generated_root"]
