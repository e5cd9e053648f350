"""Stage 2 of the data path: symbolic dynamics and the C sources generated from them.

:func:`derive` runs Pinocchio's algorithms on CasADi symbols (through the compiled bridge) and
returns named casadi Functions; :func:`write_sources` turns Functions into one C file (CasADi's
code, the structure-of-arrays code of :mod:`oscarm.symbolic.soa`, the batch drivers), and
:func:`write_loop_sources` writes a closed-loop kernel's. Compiling them is the runtime's job
(:mod:`oscarm.runtime.build`); :func:`oscarm.generate` does both, cached.
"""

from oscarm.symbolic.closed_loop import build_step, write_loop_sources
from oscarm.symbolic.codegen import code_digest, hash_inputs, write_sources
from oscarm.symbolic.derive import SIGNATURES, FieldMap, SymbolicModel, derive, derive_field_map

__all__ = ["SIGNATURES", "FieldMap", "SymbolicModel", "build_step", "code_digest", "derive", "derive_field_map",
           "hash_inputs", "write_loop_sources", "write_sources"]
