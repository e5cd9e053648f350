"""Stage 3 of the data path: the compiled dynamics called from Python with numpy arrays.

:func:`load` opens a folder written by :func:`oscarm.symbolic.generate`; the returned
:class:`CompiledModel` evaluates every term for one state or a batch, in a safe style (fresh
arrays) or a lean one (:class:`Workspace`, preallocated buffers). Nothing here imports
Pinocchio or CasADi.
"""

from oscarm.runtime.library import CompiledModel, Workspace, load, read_manifest

__all__ = ["CompiledModel", "Workspace", "load", "read_manifest"]
