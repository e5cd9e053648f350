"""Layers point one way, and the package imports from the working tree.

Allowed imports, lazy ones inside functions included: urdf -> neutral; symbolic -> urdf,
neutral; runtime -> neutral (never casadi, pinocchio or the model-file readers); tuning ->
runtime, neutral; the neutral modules -> nothing of oscarm but each other. Only the package
root, the CLI and the building layer (generation, simulation, report) may import every stage.
"""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest

import oscarm

PACKAGE = Path(oscarm.__file__).parent
REPO = Path(__file__).resolve().parents[1]
NEUTRAL = {"oscarm.errors", "oscarm.checks", "oscarm.manifest", "oscarm.experiment", "oscarm.records", "oscarm.machine",
           "oscarm.coordinates", "oscarm.stability"}
BUILDING = {"oscarm", "oscarm.__main__", "oscarm.cli", "oscarm.generation", "oscarm.simulation", "oscarm.report",
            "oscarm.verify", "oscarm.ship_deck", "oscarm.rig"}
STAGES = ("urdf", "symbolic", "runtime", "tuning")
#: Which layers a layer may import.
ALLOWED = {
    "neutral": {"neutral"},
    "urdf": {"urdf", "neutral"},
    "symbolic": {"symbolic", "urdf", "neutral"},
    "runtime": {"runtime", "neutral"},
    "tuning": {"tuning", "runtime", "neutral"},
}
#: Libraries a layer must not need: the runtime runs where only numpy is (a cluster worker).
FORBIDDEN_LIBRARIES = {
    "neutral": {"casadi", "pinocchio", "xacro", "yourdfpy", "matplotlib", "scipy"},
    "runtime": {"casadi", "pinocchio", "xacro", "yourdfpy"},
    "tuning": {"casadi", "pinocchio", "xacro", "yourdfpy"},
}


def layer(module: str) -> str:
    """The layer of an oscarm module name."""
    if module in NEUTRAL:
        return "neutral"
    parts = module.split(".")
    if len(parts) >= 2 and parts[1] in STAGES:
        return parts[1]
    if module in BUILDING:
        return "building"
    raise AssertionError(f"{module} belongs to no layer: add it to one in tests/test_layers.py")


def imported_modules(source: str, module: str, is_package: bool = False) -> set[str]:
    """Every module an oscarm module imports, at the top or inside functions.

    ``is_package``: the module is a package's ``__init__``, so relative imports start from it.
    """
    names = set()
    package = module if is_package else module.rsplit(".", 1)[0]
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(parent + ([base] if base else []))
            names.add(base)
            # `from oscarm.symbolic import codegen` imports a module too.
            names.update(f"{base}.{alias.name}" for alias in node.names if base.startswith("oscarm"))
    return names


def oscarm_modules() -> dict[str, Path]:
    """Module name -> file of every module of the package (the stage folders are linked in)."""
    out = {}
    for root, _, files in os.walk(PACKAGE, followlinks=True):
        for name in files:
            if name.endswith(".py"):
                path = Path(root) / name
                parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
                out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def layer_of_import(name: str, known: set[str]) -> str:
    """The layer of an imported oscarm name: of the longest known module it starts with (a
    compiled module such as oscarm.symbolic._bridge, or oscarm.x.name, belongs to oscarm.x)."""
    parts = name.split(".")
    for k in range(len(parts), 0, -1):
        prefix = ".".join(parts[:k])
        if prefix in known:
            return layer(prefix)
    raise AssertionError(f"{name} is in no module of the package")


def violations(module: str, source: str, known: set[str], is_package: bool = False) -> list[str]:
    """The back-references and forbidden libraries of one module."""
    mine = layer(module)
    found = []
    for name in sorted(imported_modules(source, module, is_package)):
        top = name.split(".")[0]
        if top == "oscarm":
            theirs = layer_of_import(name, known)
            if mine != "building" and theirs not in ALLOWED[mine]:
                found.append(f"{module} ({mine}) imports {name} ({theirs})")
        elif top in FORBIDDEN_LIBRARIES.get(mine, ()):
            found.append(f"{module} ({mine}) imports {top}")
    return found


def test_every_module_imports_only_earlier_layers():
    modules = oscarm_modules()
    assert {"oscarm.runtime.simulation", "oscarm.tuning.grey", "oscarm.manifest", "oscarm.simulation"} <= set(modules)
    found = [v for name, path in modules.items()
             for v in violations(name, path.read_text(), set(modules), path.name == "__init__.py")]
    assert found == []


@pytest.mark.parametrize("module, source, expected", [
    ("oscarm.symbolic.codegen", "def f():\n    from oscarm.runtime.library import load\n",
     "oscarm.symbolic.codegen (symbolic) imports oscarm.runtime.library (runtime)"),
    ("oscarm.runtime.simulation", "import casadi as ca\n", "oscarm.runtime.simulation (runtime) imports casadi"),
    ("oscarm.tuning.grey", "from oscarm.simulation import Simulator\n",
     "oscarm.tuning.grey (tuning) imports oscarm.simulation (building)"),
    ("oscarm.experiment", "from oscarm.runtime import load\n", "oscarm.experiment (neutral) imports oscarm.runtime (runtime)"),
    ("oscarm.runtime.build", "from . import library\nfrom ..symbolic import derive\n",
     "oscarm.runtime.build (runtime) imports oscarm.symbolic (symbolic)"),
    ("oscarm.runtime", "from ..symbolic import derive\n", "oscarm.runtime (runtime) imports oscarm.symbolic (symbolic)"),
    ("oscarm.runtime.library", "from oscarm.symbolic._bridge import BRIDGE_VERSION\n",
     "oscarm.runtime.library (runtime) imports oscarm.symbolic._bridge (symbolic)"),
])
def test_the_check_finds_a_back_reference(module, source, expected):
    """The walk sees imports inside functions, relative ones (from a package's __init__ too)
    and compiled modules; it would catch each of these."""
    known = set(oscarm_modules())
    assert expected in violations(module, source, known, is_package=module == "oscarm.runtime")


def _python(code: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=cwd)


def test_runtime_and_tuning_load_without_casadi_pinocchio_or_the_model_readers(tmp_path):
    code = ("import sys\nimport oscarm.runtime, oscarm.tuning, oscarm.tuning.search, oscarm.tuning.modification\n"
            "import oscarm.experiment, oscarm.manifest\n"
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'casadi', 'pinocchio', 'xacro', 'yourdfpy'}))")
    proc = _python(code, tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"


@pytest.mark.parametrize("name", ["runtime", "tuning", "symbolic", "urdf", "core"])
def test_stage_folders_are_not_top_level_names(name, tmp_path):
    proc = _python(f"import {name}", tmp_path)
    assert proc.returncode != 0 and "No module named" in proc.stderr


def test_the_package_is_imported_from_the_working_tree(tmp_path):
    """An edit takes effect at once: every module resolves to the checkout, not a copy."""
    code = ("import oscarm, oscarm.runtime.simulation as s, oscarm.tuning.grey as g, oscarm.generation as b\n"
            "import os\nprint('\\n'.join(os.path.realpath(m.__file__) for m in (oscarm, s, g, b)))")
    proc = _python(code, tmp_path)
    assert proc.returncode == 0, proc.stderr
    files = [Path(p) for p in proc.stdout.split()]
    assert files == [REPO / "core/oscarm/__init__.py", REPO / "runtime/simulation.py", REPO / "tuning/grey.py",
                     REPO / "core/oscarm/generation.py"]


def test_version_is_written_once():
    """pyproject.toml reads the version from oscarm/__init__.py; the metadata agrees."""
    from importlib.metadata import version

    assert version("oscarm") == oscarm.__version__
    assert "version =" not in (REPO / "pyproject.toml").read_text().split("[project]")[1].split("[")[0]


def test_the_stages_are_attributes_of_the_package():
    """``import oscarm; oscarm.urdf.load_description(...)``, as the README writes it."""
    import oscarm
    from oscarm.urdf import load_description

    assert oscarm.urdf.load_description is load_description
    with pytest.raises(AttributeError, match="no attribute 'nowhere'"):
        oscarm.nowhere  # noqa: B018
