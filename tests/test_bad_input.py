"""Every bad input gets a one-line error naming the culprit, a non-zero exit, no output files."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from oscarm.cli import main
from oscarm.errors import InvalidValue
from oscarm.urdf import DEFAULT_PARAMS, load_description

XACRO = DEFAULT_PARAMS.parent.parent / "arm2r_on_spring_base.urdf.xacro"


def run_cli(args, capsys):
    code = main(args)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def assert_one_line_error(code, out, err, *fragments):
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("oscarm: error: ")
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])
    assert out == ""


def write_model(tmp_path: Path, xacro_text: str | None = None, params_edit=lambda s: s) -> Path:
    xacro = tmp_path / "model.urdf.xacro"
    xacro.write_text(XACRO.read_text() if xacro_text is None else xacro_text)
    text = DEFAULT_PARAMS.read_text().replace('xacro = "../arm2r_on_spring_base.urdf.xacro"', f'xacro = "{xacro}"')
    params = tmp_path / "params.toml"
    params.write_text(params_edit(text))
    return params


def no_builds(generated_dir) -> None:
    leftovers = [p.name for p in generated_dir.iterdir() if p.name.startswith((".tmp-", ".old-"))]
    assert leftovers == []


@pytest.mark.parametrize(
    "assignment, fragments",
    [
        ("nope=1", ("unknown parameter 'nope'",)),
        ("m1=abc", ("parameter 'm1'", "not a number")),
        ("m1=nan", ("parameter 'm1' is NaN",)),
        ("m1=0", ("parameter 'm1'", "mass must be > 0")),
        ("m2=-0.1", ("parameter 'm2'", "mass must be > 0")),
        ("Mb=0", ("parameter 'Mb'", "mass must be > 0")),
        ("a1=0", ("parameter 'a1'", "length must be > 0")),
        ("a2=-1", ("parameter 'a2'", "length must be > 0")),
        ("Kb=-1", ("parameter 'Kb'", "stiffness must be >= 0")),
        ("Cb=-0.5", ("parameter 'Cb'", "damping must be >= 0")),
        ("g=-9.81", ("parameter 'g'", "gravity must be >= 0")),
        ("m1", ("--set expects NAME=VALUE",)),
    ],
)
def test_bad_parameter_override(assignment, fragments, capsys, generated_dir):
    before = set(generated_dir.iterdir())
    assert_one_line_error(*run_cli(["generate", "--set", assignment], capsys), *fragments)
    assert set(generated_dir.iterdir()) == before


def test_bad_value_in_the_file(tmp_path, capsys):
    params = write_model(tmp_path, params_edit=lambda s: s.replace("value = 0.50\n", "value = nan\n", 1))
    assert_one_line_error(*run_cli(["generate", "--params", str(params)], capsys), str(params), "'m1' is NaN")
    params = write_model(tmp_path, params_edit=lambda s: s.replace("value = 0.50\n", 'value = "heavy"\n', 1))
    assert_one_line_error(*run_cli(["generate", "--params", str(params)], capsys), "'m1'", "not a number")
    params = write_model(tmp_path, params_edit=lambda s: s + "\n[parameters.junk]\nvalue = 1\n")
    assert_one_line_error(*run_cli(["generate", "--params", str(params)], capsys), "'junk'", "lacks unit, kind, source")
    # A misspelt field is named (with the field meant), not the one it hides reported missing.
    params = write_model(tmp_path, params_edit=lambda s: s.replace("value = 0.50\n", "valeu = 0.50\n", 1))
    assert_one_line_error(*run_cli(["generate", "--params", str(params)], capsys), "'valeu'", "did you mean 'value'?")


def test_invalid_toml(tmp_path, capsys):
    params = tmp_path / "broken.toml"
    params.write_text("[model\nname = 'x'\n")
    assert_one_line_error(*run_cli(["generate", "--params", str(params)], capsys), str(params), "invalid TOML")


def test_missing_parameter_file(tmp_path, capsys):
    missing = tmp_path / "absent.toml"
    assert_one_line_error(*run_cli(["generate", "--params", str(missing)], capsys), "cannot read parameter file", str(missing))


def test_malformed_xacro(tmp_path, capsys, generated_dir):
    params = write_model(tmp_path, "<robot name='x'><link name='a'></robot>")
    assert_one_line_error(*run_cli(["generate", "--params", str(params)], capsys),
                          "model.urdf.xacro", "malformed XML", "mismatched tag")
    no_builds(generated_dir)


def test_xacro_argument_without_parameter(tmp_path, capsys):
    text = XACRO.read_text().replace('<xacro:arg name="a1" default=""/>',
                                     '<xacro:arg name="a1" default=""/>\n  <xacro:arg name="a3" default=""/>')
    params = write_model(tmp_path, text)
    assert_one_line_error(*run_cli(["generate", "--params", str(params)], capsys), "xacro argument(s) a3 have no parameter")


def test_missing_tip_frame(tmp_path, capsys):
    params = write_model(tmp_path, params_edit=lambda s: s.replace('tip_frame = "tip"', 'tip_frame = "hand"'))
    assert_one_line_error(*run_cli(["generate", "--params", str(params)], capsys), "no tip frame (link) 'hand'")


def test_missing_base_joint(tmp_path, capsys):
    params = write_model(tmp_path, params_edit=lambda s: s.replace('base_joint = "x_b"', 'base_joint = "slider"'))
    assert_one_line_error(*run_cli(["generate", "--params", str(params)], capsys), "no base joint 'slider'")


def test_a_joint_that_moves_no_inertia_is_refused_by_name(tmp_path, capsys):
    """The 2R with its forearm's point mass on the elbow's axis: the elbow carries no inertia
    (M's entry for theta2 is 0 at every pose, its acceleration undefined), refused in one line
    when the model is read."""
    text = XACRO.read_text()
    forearm = '<xacro:point_mass mass="$(arg m2)" x="${a2}"/>'
    assert forearm in text
    params = write_model(tmp_path, text.replace(forearm, '<xacro:point_mass mass="$(arg m2)" x="0"/>'))
    assert_one_line_error(*run_cli(["generate", "--params", str(params)], capsys), "joint 'theta2' moves no inertia")
    with pytest.raises(InvalidValue, match="joint 'theta2' moves no inertia"):
        load_description(params)  # the model's reading refuses it: no verb builds anything for it


@pytest.mark.parametrize("edit, words", [
    (lambda s: s.replace('tip_frame = "tip"', 'tip_frame = "lnk2"'), "no tip frame (link) 'lnk2' (did you mean 'link2'?)"),
    (lambda s: s.replace('base_joint = "x_b"', 'base_joint = "x_bb"'), "no base joint 'x_bb' (did you mean 'x_b'?)"),
])
def test_a_misspelt_frame_or_joint_names_the_nearest(tmp_path, capsys, edit, words):
    params = write_model(tmp_path, params_edit=edit)
    assert_one_line_error(*run_cli(["generate", "--params", str(params)], capsys), words)


@pytest.mark.parametrize("joint_type", ["floating", "planar"])
def test_unsupported_joint_type(tmp_path, capsys, joint_type):
    text = XACRO.read_text().replace('<joint name="theta2" type="revolute">', f'<joint name="theta2" type="{joint_type}">')
    params = write_model(tmp_path, text)
    assert_one_line_error(*run_cli(["generate", "--params", str(params)], capsys),
                          "joint 'theta2'", f"unsupported type '{joint_type}'")


def test_spring_on_unknown_joint(tmp_path, capsys):
    params = write_model(tmp_path, params_edit=lambda s: s.replace(
        '[springs]      # joint name = stiffness parameter (enters K, Eq. 4)\nx_b = "Kb"', '[springs]\nslider = "Kb"'))
    assert_one_line_error(*run_cli(["generate", "--params", str(params)], capsys), "[springs] names 'slider'")


def test_a_misspelt_initial_joint_in_the_parameter_file_is_named_with_the_nearest(tmp_path, capsys):
    params = write_model(tmp_path, params_edit=lambda s: s.replace("theta1 = 0.785", "theta_1 = 0.785", 1))
    assert_one_line_error(*run_cli(["simulate", "--params", str(params)], capsys),
                          "params.toml: [initial] names 'theta_1', which is not a joint (did you mean 'theta1'?)")


def test_a_base_without_a_spring_is_named(capsys):
    assert_one_line_error(*run_cli(["simulate", "--set", "Kb=0"], capsys),
                          "base joint x_b has no spring (its stiffness is 0)", "its [springs] parameter needs a value > 0")


@pytest.mark.parametrize(
    "args, fragments",
    [
        (["--q", "0,1"], ("--q needs 3 values (x_b, theta1, theta2), got 2",)),
        (["--q", "0,1,2,3"], ("--q needs 3 values",)),
        (["--q", "0,1,2", "--v", "1"], ("--v needs 3 values",)),
        (["--q", "nan,0,0"], ("--q has non-finite entries",)),
        (["--q", "0,inf,0"], ("--q has non-finite entries",)),
        (["--q", "0,a,0"], ("--q expects comma-separated numbers",)),
        (["--q", "0,0,0", "--v", "0,0,-inf"], ("--v has non-finite entries",)),
    ],
)
def test_eval_bad_state(args, fragments, capsys):
    assert_one_line_error(*run_cli(["eval", *args], capsys), *fragments)


def test_eval_no_compiler(capsys, monkeypatch, tmp_path):
    monkeypatch.setenv("OSCARM_GENERATED_DIR", str(tmp_path / "fresh"))
    monkeypatch.setenv("CC", "definitely-not-a-compiler")
    assert_one_line_error(*run_cli(["eval", "--q", "0,0.5,0.5"], capsys), "no C compiler found", "definitely-not-a-compiler")


def test_console_script_exit_status(tmp_path):
    """The installed entry point, in a real process: exit 2 and one line on stderr."""
    exe = Path(sys.executable).with_name("oscarm")
    proc = subprocess.run([str(exe), "eval", "--q", "1,2"], capture_output=True, text=True,
                          env={**os.environ, "OSCARM_GENERATED_DIR": str(tmp_path)})
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == ["oscarm: error: --q needs 3 values (x_b, theta1, theta2), got 2"]
