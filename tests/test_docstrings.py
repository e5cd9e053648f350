"""The public API is documented: every public function and class has a docstring, and every
parameter of the main entry points is described in it (numpydoc "Parameters")."""

from __future__ import annotations

import importlib
import inspect

import pytest

MODULES = ["oscarm", "oscarm.errors", "oscarm.manifest", "oscarm.experiment", "oscarm.records", "oscarm.machine",
           "oscarm.generation", "oscarm.simulation", "oscarm.report", "oscarm.urdf", "oscarm.symbolic",
           "oscarm.runtime", "oscarm.runtime.build", "oscarm.runtime.simulation", "oscarm.tuning", "oscarm.tuning.grey",
           "oscarm.tuning.sweeps", "oscarm.tuning.modification", "oscarm.tuning.search", "oscarm.tuning.gm11",
           "oscarm.tuning.study", "oscarm.tuning.cluster"]
ENTRY_POINTS = ["oscarm.compile_model", "oscarm.simulation.simulate", "oscarm.generation.generate",
                "oscarm.generation.generate_closed_loop", "oscarm.runtime.load_closed_loop",
                "oscarm.runtime.simulation.ClosedLoop.run", "oscarm.runtime.build.compile_folder",
                "oscarm.tuning.search.grid_sweep", "oscarm.tuning.search.robustness",
                "oscarm.tuning.search.differential_evolution_gains", "oscarm.tuning.modification.zn_comparison",
                "oscarm.symbolic.derive", "oscarm.urdf.load_description", "oscarm.tuning.grey.grey_relational_grades",
                "oscarm.tuning.sweeps.sweep", "oscarm.tuning.modification.modification_process",
                "oscarm.report.reproduce", "oscarm.runtime.library.CompiledModel.batch",
                "oscarm.tuning.study.grid", "oscarm.tuning.study.montecarlo", "oscarm.tuning.study.run_study",
                "oscarm.tuning.study.run_chunk", "oscarm.tuning.cluster.chunks_on_dask",
                "oscarm.runtime.build.build_source"]


@pytest.mark.parametrize("module", MODULES)
def test_public_names_have_docstrings(module):
    mod = importlib.import_module(module)
    names = getattr(mod, "__all__", [n for n in vars(mod) if not n.startswith("_")])
    for name in names:
        obj = getattr(mod, name)
        if (inspect.isfunction(obj) or inspect.isclass(obj)) and obj.__module__.startswith("oscarm"):
            assert inspect.getdoc(obj), f"{module}.{name} has no docstring"


@pytest.mark.parametrize("path", ENTRY_POINTS)
def test_every_parameter_is_documented(path):
    module, _, name = path.rpartition(".")
    try:
        obj = getattr(importlib.import_module(module), name)
    except ModuleNotFoundError:
        module, _, cls = module.rpartition(".")
        obj = getattr(getattr(importlib.import_module(module), cls), name)
    doc = inspect.getdoc(obj)
    for parameter in inspect.signature(obj).parameters:
        if parameter in ("self", "args", "kwargs", "inputs"):
            continue
        assert f"{parameter} :" in doc or f"{parameter}," in doc or f", {parameter}" in doc, f"{path}: {parameter} undocumented"


def test_unknown_keywords_raise():
    from oscarm.experiment import Experiment

    with pytest.raises(TypeError):
        Experiment(horizn=2.0)
