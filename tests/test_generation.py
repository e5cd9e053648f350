"""Code generation: hashing, reuse, regeneration after a change, corruption, locking."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

import oscarm
from oscarm import FileProblem, OscarmError
from oscarm.cli import main
from oscarm.generation import generate
from oscarm.runtime import load
from oscarm.urdf import DEFAULT_PARAMS, load_description


def _pinocchio_M(description, q):
    model = description.pinocchio_model()
    M = pin.crba(model, model.createData(), q)
    return np.triu(M) + np.triu(M, 1).T


def _leftovers(root: Path) -> list[str]:
    return [p.name for p in root.iterdir() if p.name.startswith((".tmp-", ".old-"))]


def test_second_generate_is_a_cache_hit(tmp_path, capsys):
    root = tmp_path / "gen"
    first = generate(load_description(), root=root)
    second = generate(load_description(), root=root)
    assert not first.cache_hit and second.cache_hit
    assert first.folder == second.folder and first.hash == second.hash
    assert [p.name for p in root.iterdir() if not p.name.startswith(".")] == [first.folder.name]


def test_cli_generate_reports_build_then_cache_hit(capsys):
    assert main(["generate", "--set", "m2=0.41", "--json"]) == 0
    first = json.loads(capsys.readouterr().out)
    assert main(["generate", "--set", "m2=0.41", "--json"]) == 0
    second = json.loads(capsys.readouterr().out)
    assert set(first) == {"folder", "hash", "cache_hit"}
    assert first["cache_hit"] is False and second["cache_hit"] is True
    assert first["folder"] == second["folder"]
    assert main(["generate", "--set", "m2=0.41"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out == [first["folder"], f"hash {first['hash']}", "cache hit"]


def test_regenerate_after_set_matches_pinocchio(capsys):
    q = np.array([0.02, 0.3, -1.1])
    assert main(["generate", "--set", "m1=0.9", "--set", "a2=0.33", "--json"]) == 0
    folder = json.loads(capsys.readouterr().out)["folder"]
    compiled = load(folder)
    reference = _pinocchio_M(load_description(None, {"m1": 0.9, "a2": 0.33}), q)
    np.testing.assert_allclose(compiled.M(q), reference, rtol=0, atol=1e-12)
    default = oscarm.compile_model()
    assert not np.allclose(default.M(q), reference)


def test_regenerate_after_editing_the_file(tmp_path):
    text = DEFAULT_PARAMS.read_text().replace("value = 2.0\nunit = \"kg\"", "value = 3.5\nunit = \"kg\"")
    text = text.replace('xacro = "../', f'xacro = "{DEFAULT_PARAMS.parent.parent}/')
    edited = tmp_path / "edited.toml"
    edited.write_text(text)
    description = load_description(edited)
    assert description.params.values()["Mb"] == 3.5
    built = generate(description)
    assert not built.cache_hit
    q = np.array([0.0, 0.4, 0.9])
    np.testing.assert_allclose(load(built).M(q), _pinocchio_M(description, q), rtol=0, atol=1e-12)
    assert load(built).M(q)[0, 0] == pytest.approx(3.5 + 0.5 + 0.3)
    assert generate(load_description(edited)).cache_hit


def test_manifest_records_inputs_and_functions():
    built = generate(load_description(), parametric=True)
    m = built.manifest
    assert m["variant"] == "parametric"
    assert m["parameter_names"] == list(load_description().params.names)
    assert m["joint_names"] == ["x_b", "theta1", "theta2"]
    for key in ("xacro_sha256", "bridge_version", "casadi_version", "pinocchio_version",
                "compiler", "compiler_version", "flags", "target_isa"):
        assert key in m["inputs"], key
    assert "theta2.placement.t.x = a1" in m["field_map"]
    assert "tip.placement.t.x = a2" in m["field_map"]
    assert "gravity.y = -g" in m["field_map"]
    assert m["functions"]["M"]["inputs"] == [{"name": "q", "shape": [3, 1]}, {"name": "p", "shape": [9, 1]}]


def test_parametric_build_is_shared_by_all_parameter_values():
    a = generate(load_description(None, {"m1": 0.7}), parametric=True)
    b = generate(load_description(None, {"m1": 0.8}), parametric=True)
    assert a.folder == b.folder


def test_editing_a_xacro_include_regenerates_the_parametric_variant(tmp_path):
    """The parametric build is shared across parameter values, so its hash covers the xacro's
    files, included ones too: moving the tip in an included file must not reuse the old code."""
    xacro_text = (DEFAULT_PARAMS.parent.parent / "arm2r_on_spring_base.urdf.xacro").read_text()
    tip = """  <joint name="tip_joint" type="fixed">
    <parent link="link2"/>
    <child link="tip"/>
    <origin xyz="${a2} 0 0" rpy="0 0 0"/>
  </joint>
"""
    assert tip in xacro_text
    (tmp_path / "robot.urdf.xacro").write_text(xacro_text.replace(tip, '  <xacro:include filename="tip.xacro"/>\n'))
    include = tmp_path / "tip.xacro"
    include.write_text('<?xml version="1.0"?>\n<robot xmlns:xacro="http://www.ros.org/wiki/xacro">\n'
                       + tip.replace("${a2} 0 0", "${a2} 0.01 0") + "</robot>\n")
    params = tmp_path / "robot.toml"
    params.write_text(DEFAULT_PARAMS.read_text().replace('xacro = "../arm2r_on_spring_base.urdf.xacro"',
                                                         'xacro = "robot.urdf.xacro"'))
    root = tmp_path / "gen"
    q = np.array([0.0, 0.4, 0.9])
    description = load_description(params)
    assert description.xacro_includes == (str(include.resolve()),)
    first = generate(description, parametric=True, root=root)
    assert generate(load_description(params), parametric=True, root=root).cache_hit
    include.write_text(include.read_text().replace("0.01 0", "0.03 0"))
    edited = load_description(params)
    second = generate(edited, parametric=True, root=root)
    assert not second.cache_hit and second.hash != first.hash
    model = pin.buildModelFromXML(edited.urdf_xml)
    data = model.createData()
    pin.framesForwardKinematics(model, data, q)
    expected = data.oMf[model.getFrameId("tip")].translation[:2]
    np.testing.assert_allclose(load(second).tip(q, p=edited.params.vector()), expected, rtol=0, atol=1e-12)


def _corrupt(folder: Path, name: str):
    path = folder / name
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("victim", ["liboscarm_model.so", "manifest.json", "oscarm_model.c"])
def test_corrupt_folder_is_an_error_until_forced(tmp_path, victim, capsys):
    root = tmp_path / "gen"
    built = generate(load_description(), root=root)
    _corrupt(built.folder, victim)
    with pytest.raises(FileProblem, match="corrupt.*--force"):
        generate(load_description(), root=root)
    with pytest.raises(OscarmError, match="corrupt"):
        load(built.folder)
    mended = generate(load_description(), root=root, force=True)
    assert not mended.cache_hit and mended.folder == built.folder
    assert load(mended).M(np.zeros(3)).shape == (3, 3)
    assert _leftovers(root) == []


def test_missing_manifest_is_corrupt(tmp_path):
    root = tmp_path / "gen"
    built = generate(load_description(), root=root)
    (built.folder / "manifest.json").unlink()
    with pytest.raises(FileProblem, match="no manifest.json"):
        generate(load_description(), root=root)


def test_no_compiler_is_a_clear_error_and_writes_nothing(tmp_path, monkeypatch):
    root = tmp_path / "gen"
    monkeypatch.setenv("CC", "no-such-compiler-oscarm")
    with pytest.raises(OscarmError, match="no C compiler found"):
        generate(load_description(), root=root)
    assert not root.exists() or _leftovers(root) == [] and not any(p.is_dir() and not p.name.startswith(".")
                                                                   for p in root.iterdir())


def test_failing_compiler_leaves_nothing_half_written(tmp_path, monkeypatch):
    root = tmp_path / "gen"
    fake = tmp_path / "fakecc"
    fake.write_text("#!/bin/sh\nfor a in \"$@\"; do case $a in --version) echo fakecc 1.0; exit 0;; esac; done\n"
                    "echo 'fakecc: internal error' >&2\nexit 1\n")
    fake.chmod(0o755)
    monkeypatch.setenv("CC", str(fake))
    with pytest.raises(OscarmError, match="compiling the generated code failed: unit 0: fakecc: internal error"):
        generate(load_description(), root=root)
    assert [p.name for p in root.iterdir() if not p.name.startswith(".")] == []
    assert _leftovers(root) == []


def test_a_unit_that_fails_to_compile_is_one_line_and_leaves_nothing(tmp_path, monkeypatch):
    """A closed-loop kernel compiles as two units at once: the second one failing (the first
    built) is the compiler's first line, named by unit, with no folder, object or library left."""
    from oscarm.experiment import Experiment
    from oscarm.generation import generate_closed_loop

    root = tmp_path / "gen"
    fake = tmp_path / "failing-unit-cc"
    fake.write_text(f"#!/bin/sh\nfor a in \"$@\"; do case $a in -DOSCARM_UNIT=1) echo 'cc1: out of memory' >&2; exit 1;; "
                    f"esac; done\nexec {shutil.which('cc')} \"$@\"\n")
    fake.chmod(0o755)
    monkeypatch.setenv("CC", str(fake))
    with pytest.raises(OscarmError, match=r"compiling the generated code failed: unit 1: cc1: out of memory\Z"):
        generate_closed_loop(load_description(), Experiment(), root=root)
    assert [p.name for p in root.iterdir() if not p.name.startswith(".")] == []
    assert _leftovers(root) == [] and list(root.rglob("*.o")) == [] and list(root.rglob("*.so")) == []


def test_the_dynamics_compiled_whole_are_the_library_of_its_two_units(tmp_path):
    """CasADi's code and the emitted code compile as two units at once; the source compiled
    whole, with the same flags, evaluates every function bit for bit alike on both batch paths."""
    import ctypes

    from oscarm.runtime.build import compile_library
    from oscarm.runtime.library import CompiledModel

    model = load(generate(load_description(), root=tmp_path / "gen"))
    assert model.manifest["build"]["units"] == 2
    whole = tmp_path / "whole"
    whole.mkdir()
    source = (model.folder / "oscarm_model.c").read_text()
    assert source.startswith("#define OSCARM_UNITS 2\n")
    (whole / "oscarm_model.c").write_text("/* one unit */" + source[source.index("\n"):])
    assert compile_library(whole)["units"] == 1
    alike = CompiledModel(model.folder, _manifest=model.manifest, _lib=ctypes.CDLL(str(whole / "liboscarm_model.so")))
    rng = np.random.default_rng(4)
    q, v = rng.uniform(-1, 1, (37, model.nq)), rng.uniform(-1, 1, (37, model.nq))
    for path in ("fast", "reference"):
        for name, inputs in (("M", (q,)), ("nle", (q, v)), ("Jdot", (q, v)), ("tip_placement", (q,))):
            rows = model.manifest["functions"][name]["outputs"][0]["shape"]
            a, b = (np.empty((37, rows[0] * rows[1])) for _ in range(2))
            model.batch(name, *inputs, out=[a], path=path)
            alike.batch(name, *inputs, out=[b], path=path)
            np.testing.assert_array_equal(a, b, err_msg=f"{path} {name}")


def test_clean_empties_the_folder(tmp_path, monkeypatch, capsys):
    root = tmp_path / "gen"
    monkeypatch.setenv("OSCARM_GENERATED_DIR", str(root))
    generate(load_description())
    assert main(["clean", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert len(out["removed"]) >= 1
    assert [p for p in root.iterdir()] == []


def test_a_new_parameter_value_reuses_the_closed_loop_kernel():
    """The kernel is parametric: --set builds nothing new, and each run uses its own values."""
    from oscarm.simulation import Simulator

    first = Simulator(overrides={"m2": 0.41})
    second = Simulator(overrides={"m2": 0.47})
    assert second.loop.folder == first.loop.folder and second.generated.cache_hit
    a, b = first.run(store_trajectories=False), second.run(store_trajectories=False)
    assert a.provenance["parameters"]["m2"] == 0.41 and b.provenance["parameters"]["m2"] == 0.47
    # A heavier tip needs more torque; the tracking error hardly depends on the model (Eq. 19:
    # exactly not in continuous mode; through the 1 ms zero-order hold here, by ~1e-6).
    assert b.metrics["effort_rms"][0, 1] > a.metrics["effort_rms"][0, 1]
    np.testing.assert_allclose(b.metrics["rms"], a.metrics["rms"], rtol=1e-5)


def test_no_hash_depends_on_where_the_model_lies(tmp_path):
    """An identical copy of the xacro and its parameter file elsewhere hits the same cache."""
    from oscarm.experiment import Experiment
    from oscarm.generation import generate_closed_loop

    root = tmp_path / "gen"
    copy = tmp_path / "elsewhere"
    copy.mkdir()
    shutil.copy(DEFAULT_PARAMS.parent.parent / "arm2r_on_spring_base.urdf.xacro", copy / "model.urdf.xacro")
    params = copy / "model.toml"
    params.write_text(DEFAULT_PARAMS.read_text().replace('xacro = "../arm2r_on_spring_base.urdf.xacro"',
                                                         'xacro = "model.urdf.xacro"'))
    for parametric in (False, True):
        original = generate(load_description(), parametric=parametric, root=root)
        moved = generate(load_description(params), parametric=parametric, root=root)
        assert moved.cache_hit and moved.folder == original.folder
    kernel = generate_closed_loop(load_description(), Experiment(), root=root)
    assert generate_closed_loop(load_description(params), Experiment(), root=root).folder == kernel.folder


def test_default_parameters_reflect_the_request():
    """The parametric folder is shared; each compile_model call sees its own values."""
    first = oscarm.compile_model(overrides={"m2": 0.33}, parametric=True)
    again = oscarm.compile_model(overrides={"m2": 0.44}, parametric=True)
    assert first.folder == again.folder
    names = list(again.parameter_names)
    assert again.default_parameters[names.index("m2")] == 0.44
    assert first.default_parameters[names.index("m2")] == 0.33
    q = np.array([0.0, 0.4, 0.9])
    np.testing.assert_allclose(again.M(q), _pinocchio_M(load_description(None, {"m2": 0.44}), q), rtol=0, atol=1e-12)


def test_a_checkout_builds_into_its_own_generated_folder(monkeypatch):
    """Without OSCARM_GENERATED_DIR a checkout's builds go to its own generated/ (git keeps the
    folder by its README), not to the user cache that every checkout and wheel shares, whose
    `oscarm clean` would remove the others' builds."""
    import subprocess

    from oscarm.runtime.build import generated_root

    repo = Path(__file__).resolve().parent.parent
    tracked = subprocess.run(["git", "-C", str(repo), "ls-files", "generated"], capture_output=True, text=True)
    if tracked.returncode != 0:
        pytest.skip("not a git checkout")
    assert tracked.stdout.split() == ["generated/README.md"]
    monkeypatch.delenv("OSCARM_GENERATED_DIR")
    assert generated_root() == repo / "generated"


def test_a_description_already_read_is_taken_as_it_is():
    """load_description(description) is the description (sweep and tune read the model once);
    with overrides it is expanded again, from its parameter set."""
    from oscarm.urdf import load_description

    description = load_description()
    assert load_description(description) is description
    heavier = load_description(description, {"m2": 1.25})
    assert heavier.params.values()["m2"] == 1.25 and description.params.values()["m2"] != 1.25
