"""Simulate the closed loop from a model file, generating its kernel on demand (building layer).

:class:`Simulator` reads a parameter file (or the built-in model), generates or reuses the
closed-loop kernel of an experiment's structure (:func:`oscarm.generate_closed_loop`) and loads
it (:func:`oscarm.runtime.load_closed_loop`); :func:`simulate` does that and runs once. To run
a kernel without the model files, CasADi, Pinocchio or a compiler (a folder copied to another
machine), load it with :func:`oscarm.runtime.load_closed_loop` instead: the results are the
same, bit for bit.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

from oscarm.checks import thread_count
from oscarm.experiment import Experiment, Gains
from oscarm.generation import generate_closed_loop
from oscarm.runtime.simulation import BoundLoop, SimulationResult, load_closed_loop
from oscarm.urdf import load_description


class Simulator(BoundLoop):
    """A closed-loop experiment ready to run: model read, kernel generated and loaded, once.

    ``Simulator(experiment).run(gains)`` is what :func:`simulate` does; keep the simulator to
    run many batches (a gain sweep) without re-reading the model or re-hashing the kernel. It
    is a :class:`~oscarm.runtime.simulation.BoundLoop` (what the tuning drivers take) whose
    plant is the parameter file's.

    Parameters
    ----------
    experiment : Experiment, optional
        What to run (default: ``Experiment()``).
    params : str, Path, ParameterSet or ModelDescription, optional
        The plant's parameter file (default: the built-in model), or its description already read.
    overrides : mapping, optional
        Parameter values replacing the file's.
    variant : {"auto", "parametric", "baked"}
        The kernel: parametric (parameters at run time) when every parameter enters affinely,
        else baked (``"auto"``, :func:`oscarm.generation.loop_variant`), or as named.
    reference_path : bool, default False
        Also compile CasADi's generated step, for ``run(..., path="reference")``
        (:func:`oscarm.generation.generate_closed_loop`).
    force : bool, default False
        Regenerate the kernel even if an up-to-date one exists.

    Attributes
    ----------
    description : oscarm.urdf.ModelDescription
        The plant's model.
    loop : oscarm.runtime.ClosedLoop
        The loaded kernel.
    experiment : Experiment
    """

    def __init__(self, experiment: Experiment | None = None, params=None, overrides: Mapping[str, object] | None = None,
                 *, variant: str = "auto", reference_path: bool = False, force: bool = False):
        experiment = experiment if experiment is not None else Experiment()
        self.description = description = load_description(params, overrides)
        self.generated = generate_closed_loop(description, experiment, variant=variant, reference_path=reference_path,
                                              force=force)
        super().__init__(load_closed_loop(self.generated), experiment, description.params.vector())

    @property
    def variant(self) -> str:
        """``"parametric"`` or ``"baked"``: the kernel's."""
        return "parametric" if self.loop.parametric else "baked"


def simulate(
    experiment: Experiment | None = None,
    gains: Gains | None = None,
    *,
    params=None,
    overrides: Mapping[str, object] | None = None,
    p_plant: np.ndarray | None = None,
    store_trajectories: bool = True,
    allow_unstable: bool = False,
    allow_large: bool = False,
    nthreads: int | None = None,
) -> SimulationResult:
    """Simulate a closed-loop experiment for a batch of gain designs.

    Parameters
    ----------
    experiment : Experiment, optional
        What to run (default: ``Experiment()``, exact CCTC, sampled at 1 ms, the Table 1 step).
    gains : Gains, optional
        Outer-loop gains per design (default: Kp = 40, Kd = 10, Ki = 0 on every axis). Ignored
        by the ZN controller, whose gains come from ``experiment.zn_*``.
    params : str, Path or ParameterSet, optional
        The plant's parameter file (default: the built-in model).
    overrides : mapping, optional
        Parameter values replacing the file's.
    p_plant : ndarray, optional
        One plant parameter vector per design, shape (n, n_parameters) in file order (the
        controller's model follows it, scaled by ``experiment.model_error``).
    store_trajectories : bool, default True
        Keep the trajectories; False keeps only the metrics (for large sweeps).
    allow_unstable : bool, default False
        Run designs that violate the Routh condition (Eq. 22) instead of refusing them.
    allow_large : bool, default False
        Run beyond the bounds of one run (stored trajectories of more than min(4 GiB, RAM / 4),
        more than :data:`~oscarm.experiment.MAX_SUBSTEPS` RK4 sub-steps per sample):
        :meth:`oscarm.runtime.ClosedLoop.run`.
    nthreads : int, optional
        Threads, 1 to :func:`oscarm.checks.max_threads` (default: all cores).

    Returns
    -------
    SimulationResult

    Raises
    ------
    InvalidValue, InvalidType
        For a thread count out of range or not an integer, before the kernel is generated;
        beyond a bound of one run without ``allow_large``.
    """
    if nthreads is not None:
        nthreads = thread_count(nthreads)  # before the build, which takes seconds
    return Simulator(experiment, params, overrides).run(
        gains, p_plant=p_plant, store_trajectories=store_trajectories, allow_unstable=allow_unstable,
        allow_large=allow_large, nthreads=nthreads,
    )
