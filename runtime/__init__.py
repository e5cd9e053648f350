"""Stage 3 of the data path: compiled code called from Python with numpy arrays.

:func:`load` opens a dynamics folder (:func:`oscarm.generate`); the returned
:class:`CompiledModel` evaluates every term for one state or a batch, in a safe style (fresh
arrays) or a lean one (:class:`Workspace`, preallocated buffers). :func:`load_closed_loop`
opens a closed-loop kernel folder (:func:`oscarm.generate_closed_loop`); its
:class:`ClosedLoop` runs CCTC/ACCTC/ZN experiments over batches of gain designs and returns
:class:`SimulationResult`. :mod:`oscarm.runtime.build` compiles generated sources.

Nothing here imports Pinocchio, CasADi or the model files: a folder is self-describing and runs
on any machine whose CPU has the build's target features.
"""

from oscarm.manifest import read_manifest
from oscarm.runtime.library import CompiledModel, Workspace, load
from oscarm.runtime.simulation import BoundLoop, ClosedLoop, SimulationResult, load_closed_loop

__all__ = ["BoundLoop", "ClosedLoop", "CompiledModel", "SimulationResult", "Workspace", "load", "load_closed_loop",
           "read_manifest"]
