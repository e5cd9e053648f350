"""The bad-input table: every class of bad input, on the command line and in the Python API.

Each command-line row asserts exit status 2, exactly one line ``oscarm: error: ...`` on stderr
that contains the row's fragments (the culprit's name), nothing on stdout, no output folder and
no build or staging leftovers. Each API row asserts the most specific exception class of
:mod:`oscarm.errors` (which is also the built-in class a Python user would catch) and the
fragment. Rows are cheap: none needs a build of its own (the default model's, shared with the
rest of the suite, at most), so the table runs in seconds.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_bad_input import XACRO, assert_one_line_error, run_cli

from oscarm.errors import InvalidType, InvalidValue, MissingFile, OscarmError
from oscarm.urdf import DEFAULT_PARAMS

PARAMS_TEXT = DEFAULT_PARAMS.read_text().replace('xacro = "../arm2r_on_spring_base.urdf.xacro"', f'xacro = "{XACRO}"')


def params(old: str, new: str, count: int = 1):
    """A parameter file: the default one with ``old`` replaced by ``new`` (which must occur)."""
    def build(tmp):
        assert old in PARAMS_TEXT, old
        path = tmp / "params.toml"
        path.write_text(PARAMS_TEXT.replace(old, new, count))
        return str(path)
    return build


def xacro(old: str, new: str):
    """A parameter file whose xacro is the default one with ``old`` replaced by ``new``."""
    def build(tmp):
        text = XACRO.read_text()
        assert old in text, old
        (tmp / "model.urdf.xacro").write_text(text.replace(old, new, 1))
        path = tmp / "params.toml"
        path.write_text(PARAMS_TEXT.replace(str(XACRO), str(tmp / "model.urdf.xacro")))
        return str(path)
    return build


def text_file(name: str, content: str | bytes):
    def build(tmp):
        path = tmp / name
        (path.write_bytes if isinstance(content, bytes) else path.write_text)(content)
        return str(path)
    return build


def config(content: str | bytes):
    return text_file("run.toml", content)


def csv(content: str | bytes):
    return text_file("m.csv", content)


GOOD_CSV = "family,gain,value,x_j\nKp,Kp,10,0.02\nKp,Kp,20,0.01\n"

#: (id, argv: items are strings or builders tmp -> str, fragments of the one error line).
CLI_CASES = [
    # --- parameter files ---
    ("params-invalid-toml", ["generate", "--params", text_file("p.toml", "[model\nname = 1\n")], ["invalid TOML"]),
    ("params-missing", ["generate", "--params", "/nonexistent/p.toml"], ["cannot read parameter file", "/nonexistent/p.toml"]),
    ("params-not-utf8", ["generate", "--params", text_file("p.toml", b"\xff\xfe[model]\n")], ["not UTF-8", "0xff"]),
    ("params-unknown-table", ["generate", "--params", params("[springs]", "[sprints]")], ["'sprints'", "did you mean 'springs'"]),
    ("params-unknown-model-key", ["generate", "--params", params('tip_frame = "tip"', 'tip_frame = "tip"\ntip_fram = 1')],
     ["'tip_fram'", "did you mean 'tip_frame'"]),
    ("params-name-traversal", ["generate", "--params", params('name = "arm2r_on_spring_base"', 'name = "../../x"')],
     ["[model] name '../../x' must match"]),
    ("params-name-empty", ["generate", "--params", params('name = "arm2r_on_spring_base"', 'name = ""')], ["[model] name"]),
    ("params-name-number", ["generate", "--params", params('name = "arm2r_on_spring_base"', "name = 5")], ["[model] name"]),
    ("params-kind-list", ["generate", "--params", params('kind = "mass"', 'kind = ["mass"]')], ["kind must be one of"]),
    ("params-kind-typo", ["generate", "--params", params('kind = "mass"', 'kind = "mas"')], ["'mas'", "did you mean 'mass'"]),
    ("params-source", ["generate", "--params", params('source = "assumption"', 'source = "guess"')], ["unknown source 'guess'"]),
    ("params-unit-number", ["generate", "--params", params('unit = "kg"', "unit = 5")], ["unit must be a non-empty string"]),
    ("params-value-string", ["generate", "--params", params("value = 0.25", 'value = "0.25"')],
     ["parameter 'a1'", "is not a number"]),
    ("params-value-bool", ["generate", "--params", params("value = 0.25", "value = true")], ["'a1'", "is not a number"]),
    ("params-value-nan", ["generate", "--params", params("value = 0.25", "value = nan")], ["'a1' is NaN"]),
    ("params-value-inf", ["generate", "--params", params("value = 0.25", "value = inf")], ["'a1' is infinite"]),
    ("params-negative-mass", ["generate", "--params", params("value = 0.50", "value = -0.5")], ["mass must be > 0"]),
    ("params-field-typo", ["generate", "--params", params('unit = "kg"', 'unit = "kg"\nnotes = "x"')],
     ["'notes'", "did you mean 'note'"]),
    ("params-task-axes-int", ["generate", "--params", params('task_axes = ["x", "y"]', "task_axes = 5")],
     ["task_axes must be a list"]),
    ("params-task-axes-twice", ["generate", "--params", params('task_axes = ["x", "y"]', 'task_axes = ["x", "x"]')],
     ["task_axes names x twice among x, y, z, rx, ry, rz"]),
    ("params-task-axes-unknown", ["generate", "--params", params('task_axes = ["x", "y"]', 'task_axes = ["x", "w"]')],
     ["task_axes must be distinct axes among x, y, z, rx, ry, rz"]),
    ("params-task-axis-unreachable", ["generate", "--params", params('task_axes = ["x", "y"]', 'task_axes = ["x", "z"]')],
     ["the tip cannot move along z"]),
    ("params-gravity-not-unit", ["generate", "--params", params("direction = [0.0, -1.0, 0.0]", "direction = [0.0, -2.0, 0.0]")],
     ["gravity direction must be a unit 3-vector"]),
    ("params-gravity-2d", ["generate", "--params", params("direction = [0.0, -1.0, 0.0]", "direction = [0.0, -1.0]")],
     ["gravity direction must be a unit 3-vector"]),
    ("params-gravity-parameter", ["generate", "--params", params('parameter = "g"', 'parameter = "m1"')],
     ["gravity parameter 'm1' is not a gravity parameter"]),
    ("params-spring-not-parameter", ["generate", "--params", params('x_b = "Kb"', 'x_b = "Kc"')],
     ["[springs] x_b = 'Kc' is not a parameter"]),
    ("params-spring-number", ["generate", "--params", params('x_b = "Kb"', "x_b = 800")],
     ["[springs] x_b must name a parameter"]),
    ("params-initial-unknown", ["generate", "--params", params("theta1 = 0.78", "theta3 = 0.78")],
     ["[initial] names 'theta3'"]),
    ("params-initial-base", ["generate", "--params", params("theta1 = 0.78", "x_b = 0.01\ntheta1 = 0.78")],
     ["[initial] names the base joint 'x_b'"]),
    ("params-initial-string", ["generate", "--params", params("theta1 = 0.7853981633974483", 'theta1 = "pi/4"')],
     ["[initial] theta1", "is not a number"]),
    ("params-friction-choice", ["generate", "--params", params('task_axes =', 'urdf_friction = "maybe"\ntask_axes =')],
     ["unknown [model] urdf_friction 'maybe'"]),
    # --- --set ---
    ("set-unknown", ["generate", "--set", "m11=1"], ["unknown parameter 'm11'", "did you mean 'm1'"]),
    ("set-not-number", ["generate", "--set", "m1=abc"], ["parameter 'm1'", "'abc' is not a number"]),
    ("set-negative", ["generate", "--set", "m1=-1"], ["mass must be > 0"]),
    ("set-no-equals", ["generate", "--set", "m1"], ["--set expects NAME=VALUE"]),
    ("set-inf", ["generate", "--set", "Kb=inf"], ["'Kb' is infinite"]),
    # --- URDF / xacro ---
    ("xacro-malformed", ["generate", "--params", xacro("</robot>", "")], ["malformed XML"]),
    ("xacro-unsupported-joint", ["generate", "--params", xacro('name="theta2" type="revolute"', 'name="theta2" type="floating"')],
     ["joint 'theta2'", "unsupported type 'floating'"]),
    ("urdf-zero-axis", ["generate", "--params", xacro('<axis xyz="0 0 1"/>', '<axis xyz="0 0 0"/>')],
     ["joint 'theta1' has axis [0.0, 0.0, 0.0]"]),
    ("urdf-negative-mass", ["generate", "--params", xacro('<xacro:point_mass mass="$(arg m2)"', '<xacro:point_mass mass="-1"')],
     ["link 'link2' has mass -1"]),
    ("urdf-inertia-not-psd", ["generate", "--params", xacro('ixx="0"', 'ixx="-1"')], ["positive semi-definite"]),
    ("urdf-missing-link", ["generate", "--params", xacro('<child link="tip"/>', '<child link="hand"/>')],
     ["joint 'tip_joint' names child link 'hand', which is not declared"]),
    ("urdf-cycle", ["generate", "--params", xacro('<link name="tip"/>', '<link name="tip"/>\n<joint name="loop" type="fixed">'
                                                  '<parent link="tip"/><child link="world"/></joint>')],
     ["a cycle"]),
    ("urdf-two-parents", ["generate", "--params", xacro('<link name="tip"/>', '<link name="tip"/>\n<joint name="twice" '
                                                        'type="fixed"><parent link="base"/><child link="link2"/></joint>')],
     ["link 'link2' is the child of two joints"]),
    ("urdf-base-continuous", ["generate", "--params", xacro('name="x_b" type="prismatic"', 'name="x_b" type="continuous"')],
     ["base joint 'x_b' is continuous, not prismatic or revolute"]),
    ("urdf-no-limit", ["generate", "--params", xacro('<limit lower="${-pi}" upper="${pi}" effort="100" velocity="20"/>', "")],
     ["joint 'theta1' has no <limit>"]),
    ("urdf-limits-inverted", ["generate", "--params", xacro('<limit lower="${-pi}" upper="${pi}" effort="100" velocity="20"/>',
                                                            '<limit lower="1" upper="-1" effort="100" velocity="20"/>')],
     ["joint 'theta1' has limits lower = 1 > upper = -1"]),
    ("urdf-duplicate-joint", ["generate", "--params", xacro('<link name="tip"/>', '<link name="tip"/>\n<link name="x"/>'
                                                            '<joint name="theta2" type="fixed"><parent link="tip"/>'
                                                            '<child link="x"/></joint>')],
     ["joint 'theta2' is declared twice"]),
    ("urdf-missing-file", ["generate", "--urdf", "/nonexistent/robot.urdf"], ["cannot read URDF/xacro file"]),
    ("urdf-tip-frame", ["generate", "--tip-frame", "hand"], ["no tip frame (link) 'hand'"]),
    ("urdf-base-joint", ["generate", "--base-joint", "slider"], ["no base joint 'slider'"]),
    # --- experiment files ---
    ("config-invalid-toml", ["simulate", "--config", config("[experiment\n")], ["invalid TOML"]),
    ("config-missing", ["simulate", "--config", "/nonexistent/run.toml"], ["cannot read experiment file"]),
    ("config-not-utf8", ["simulate", "--config", config(b"[experiment]\nhorizon = 1 # \xe9\n")], ["not UTF-8"]),
    ("config-unknown-table", ["simulate", "--config", config("[experimnt]\nhorizon = 1\n")],
     ["'experimnt'", "did you mean 'experiment'"]),
    ("config-model-table", ["simulate", "--config", config("[model]\nname = 'x'\n")], ["unknown table 'model'"]),
    ("config-unknown-field", ["simulate", "--config", config("[experiment]\nhorizn = 1\n")],
     ["'horizn'", "did you mean 'horizon'"]),
    ("config-gain-string", ["simulate", "--config", config('[gains]\nKp = "abc"\n')], ["gains.Kp: 'abc' is not a number"]),
    ("config-gain-three", ["simulate", "--config", config("[gains]\nKp = [1, 2, 3]\n")], ["gains.Kp needs 1 or 2 values"]),
    ("config-gain-unknown", ["simulate", "--config", config("[gains]\nKx = 1\n")], ["unknown gain in [gains] 'Kx'"]),
    ("config-gain-empty", ["simulate", "--config", config("[gains]\nKp = []\n")], ["gains.Kp is an empty list"]),
    ("config-gain-inf", ["simulate", "--config", config("[gains]\nKp = inf\n")], ["gains.Kp is infinite"]),
    ("config-step-one", ["simulate", "--config", config("[experiment]\nstep = 5\n")], ["step needs 2 values"]),
    ("config-step-string", ["simulate", "--config", config('[experiment]\nstep = ["0.01", "0.02"]\n')],
     ["step: '0.01' is not a number"]),
    ("config-noise-seed-float", ["simulate", "--config", config("[experiment]\nnoise_seed = 1.5\n")],
     ["noise_seed must be an integer"]),
    ("config-model-error-string", ["simulate", "--config", config('[experiment]\nmodel_error = {m2 = "big"}\n')],
     ["model_error['m2']: 'big' is not a number"]),
    ("config-model-error-list", ["simulate", "--config", config("[experiment]\nmodel_error = [1.2]\n")],
     ["model_error must be a table"]),
    ("config-delay-string", ["simulate", "--config", config('[experiment]\ndelay = "no"\n')], ["delay must be true or false"]),
    ("config-cancel-string", ["simulate", "--config", config('[experiment]\ncancel_spring = "false"\n')],
     ["cancel_spring must be true or false"]),
    ("config-mode-typo", ["simulate", "--config", config('[experiment]\nmode = "sampeld"\n')],
     ["unknown mode 'sampeld'", "did you mean 'sampled'"]),
    ("config-mode-number", ["simulate", "--config", config("[experiment]\nmode = 1\n")], ["mode must be one of"]),
    ("config-T-not-multiple", ["simulate", "--config", config("[experiment]\nT = 0.001\ndt = 0.0003\n")],
     ["must be an integer multiple of dt"]),
    ("config-dt-above-T", ["simulate", "--config", config("[experiment]\nT = 0.001\ndt = 0.002\n")],
     ["must not exceed the sampling period"]),
    ("config-horizon-negative", ["simulate", "--config", config("[experiment]\nhorizon = -1.0\n")], ["horizon must be > 0"]),
    ("config-integer-overflow", ["simulate", "--config", config("[experiment]\nhorizon = 1" + "0" * 400 + "\n")],
     ["is too large for a number"]),
    ("sweep-substeps", ["sweep", "--config", config("[experiment]\ndt = 1e-5\n")], ["exceeds 64"]),
    ("config-experiment-not-table", ["simulate", "--config", config("experiment = 5\n")], ["[experiment] must be a table"]),
    # --- experiment flags ---
    ("flag-horizon-inf", ["simulate", "--horizon", "inf"], ["horizon is infinite"]),
    ("flag-horizon-text", ["simulate", "--horizon", "abc"], ["--horizon expects a number"]),
    ("flag-noise-seed-negative", ["simulate", "--noise-seed", "-1"], ["noise_seed must be an integer >= 0"]),
    ("flag-noise-seed-float", ["simulate", "--noise-seed", "1.5"], ["--noise-seed expects an integer"]),
    ("flag-kp-text", ["simulate", "--kp", "abc"], ["--kp expects comma-separated numbers"]),
    ("flag-kp-three", ["simulate", "--kp", "1,2,3"], ["--kp needs 2 values"]),
    ("flag-kp-negative", ["simulate", "--kp", "-1", "--horizon", "0.01"], ["Kp must be > 0"]),
    ("flag-ki-routh", ["simulate", "--ki", "1e6", "--horizon", "0.01"], ["violates the Routh condition (Eq. 22)"]),
    ("flag-torque-negative", ["simulate", "--torque-limit", "-5"], ["torque_limit must be > 0"]),
    ("flag-torque-text", ["simulate", "--torque-limit", "abc"], ["--torque-limit expects"]),
    ("flag-model-error-unknown", ["simulate", "--model-error", "m9=1.2"], ["model error names 'm9'"]),
    ("flag-model-error-negative", ["simulate", "--model-error", "m2=-1"], ["model error factor for 'm2' must be a positive"]),
    ("flag-model-error-spread", ["simulate", "--model-error", "uniform:abc"], ["expected uniform:WIDTH[:SEED]"]),
    ("flag-q0-text", ["simulate", "--q0", "theta1=abc"], ["--q0 expects NAME=VALUE"]),
    ("flag-q0-unknown", ["simulate", "--q0", "theta9=0.5", "--horizon", "0.01"], ["theta9"]),
    ("flag-circle-axes", ["simulate", "--reference", "circle", "--circle-axes", "x,x"], ["circle_axes must name two different"]),
    ("flag-reference", ["simulate", "--reference", "wobble"], ["unknown reference 'wobble'"]),
    ("flag-continuous-delay", ["simulate", "--mode", "continuous", "--delay"], ["need mode = 'sampled'"]),
    ("flag-animate-no-out", ["simulate", "--animate"], ["--animate needs --out"]),
    ("flag-experiment-on-generate", ["generate", "--horizon", "1"], ["--horizon is an experiment option"]),
    ("base-outside-limits", ["simulate", "--set", "Kb=10"], ["would start at", "outside its URDF limits [-0.5, 0.5]"]),
    # --- bounded cost ---
    ("flag-dt-tiny", ["simulate", "--dt", "1e-300"], ["1e+297 RK4 steps (at most 1e+10"]),
    ("flag-substeps", ["simulate", "--dt", "1e-5"], ["100 RK4 sub-steps per sample exceeds 64", "--allow-large"]),
    ("flag-long-horizon-stored", ["simulate", "--horizon", "1e5"], ["needs 20.0 GB", "min(4 GiB, RAM / 4)"]),
    # --- output folders ---
    ("out-is-file", ["simulate", "--out", text_file("taken", "x")], ["a file is in the way"]),
    ("out-under-file", ["simulate", "--out", lambda tmp: str(tmp / "taken" / "sub") if (tmp / "taken").write_text("x") else ""],
     ["is a file, not a folder"]),
    ("reproduce-out-is-file", ["reproduce", "--quick", "--out", text_file("taken", "x")], ["a file is in the way"]),
    # --- eval ---
    ("eval-q-count", ["eval", "--q", "0,1"], ["--q needs 3 values"]),
    ("eval-q-nan", ["eval", "--q", "nan,0,0"], ["--q has non-finite entries"]),
    # --- gra ---
    ("gra-missing-column", ["gra", csv("family,gain,value\nKp,Kp,10\n")], ["missing column(s) x_j"]),
    ("gra-one-design", ["gra", csv("family,gain,value,x_j\nKp,Kp,10,0.01\n")], ["needs at least 2"]),
    ("gra-duplicate", ["gra", csv("family,gain,value,x_j\nKp,Kp,10,0.01\nKp,Kp,10,0.02\n")], ["Kp = 10 repeats line 2"]),
    ("gra-gain-mismatch", ["gra", csv("family,gain,value,x_j\nKp,Kp,10,0.01\nKp,Kd,20,0.02\n")],
     ["a row of family Kp varies Kd"]),
    ("gra-inf-gain", ["gra", csv("family,gain,value,x_j\nKp,Kp,inf,0.01\nKp,Kp,20,0.02\n")], ["value is infinite"]),
    ("gra-not-utf8", ["gra", csv(b"family,gain,value,x_j\nKp,Kp,10,0.01\xff\n")], ["not UTF-8"]),
    ("gra-short-row", ["gra", csv("family,gain,value,x_j\nKp,Kp,10,0.01\nKp,Kp,20\n")], ["expected the 4 columns"]),
    ("gra-family-typo", ["gra", csv("family,gain,value,x_j\nKq,Kq,10,0.01\nKq,Kq,20,0.02\n")], ["unknown family 'Kq'"]),
    ("gra-negative-gain", ["gra", csv("family,gain,value,x_j\nKp,Kp,-10,0.01\nKp,Kp,20,0.02\n")], ["Kp must be > 0"]),
    ("gra-zeta", ["gra", csv(GOOD_CSV), "--zeta", "2"], ["zeta must be in [0, 1]"]),
    ("gra-form", ["gra", csv(GOOD_CSV), "--form", "other"], ["unknown form 'other'"]),
    # --- sweep, tune, verify ---
    ("sweep-axis", ["sweep", "--axis", "w"], ["unknown axis 'w'"]),
    ("sweep-zeta-text", ["sweep", "--zeta", "half"], ["--zeta expects a number"]),
    ("tune-start-count", ["tune", "--start", "1,2"], ["--start needs 3 values"]),
    ("tune-axis", ["tune", "--axis", "z"], ["unknown axis 'z'"]),
    ("verify-samples-text", ["verify", "--samples", "abc"], ["--samples expects an integer"]),
    ("verify-samples-zero", ["verify", "--samples", "0"], ["--samples must be between 1 and 1,000,000"]),
    ("verify-samples-huge", ["verify", "--samples", "99999999999999999999"], ["--samples must be between 1 and"]),
    ("flag-model-error-seed", ["simulate", "--model-error", "uniform:0.1:-1"], ["SEED an integer >= 0"]),
    ("flag-model-error-parts", ["simulate", "--model-error", "uniform:0.1:1:junk"], ["expected uniform:WIDTH[:SEED]"]),
    ("flag-model-error-twice", ["simulate", "--model-error", "m2=1.2,m2=5"], ["names 'm2' twice"]),
    ("flag-q0-twice", ["simulate", "--q0", "theta1=0.5,theta1=0.7"], ["--q0 names 'theta1' twice"]),
    ("flag-out-empty", ["simulate", "--out", ""], ["--out needs a folder name"]),
]


def _argv(items, tmp):
    return [item(tmp) if callable(item) else item for item in items]


def _leftovers(*folders) -> list[str]:
    return sorted(p.name for folder in folders if folder.exists() for p in folder.iterdir()
                  if p.name.startswith((".tmp-", ".old-", ".oscarm-out-")))


@pytest.mark.parametrize("argv, fragments", [c[1:] for c in CLI_CASES], ids=[c[0] for c in CLI_CASES])
def test_cli_bad_input(argv, fragments, tmp_path, capsys, generated_dir):
    args = _argv(argv, tmp_path)
    verb_writes = args[0] in ("simulate", "gra", "reproduce") and "--out" not in args and "--animate" not in args
    out = tmp_path / "out"
    if verb_writes:
        args += ["--out", str(out)]
    assert_one_line_error(*run_cli(args, capsys), *fragments)
    assert not out.exists()
    assert _leftovers(generated_dir, tmp_path) == []


def _api_cases():
    import oscarm
    from oscarm.experiment import Experiment, Gains, parse_model_error
    from oscarm.tuning.grey import grey_relational_grades
    from oscarm.urdf import load_description, load_parameters

    return [
        ("load-parameters-int", lambda: load_parameters(5), InvalidType, "must be a path"),
        ("load-parameters-missing", lambda: load_parameters("/nonexistent.toml"), MissingFile, "/nonexistent.toml"),
        ("compile-model-int", lambda: oscarm.compile_model(params=5), InvalidType, "must be a path"),
        ("overrides-list", lambda: load_parameters(None, [("m1", 1)]), InvalidType, "mapping"),
        ("override-numpy-ok", lambda: load_parameters(None, {"m1": np.float32(-1)}), InvalidValue, "mass must be > 0"),
        ("override-bool", lambda: load_parameters(None, {"m1": True}), InvalidType, "is not a number"),
        ("override-unknown", lambda: load_parameters(None, {"mm1": 1.0}), InvalidValue, "did you mean 'm1'"),
        ("description-unreachable-axis", lambda: load_description(
            __import__("dataclasses").replace(load_parameters(), task_axes=("x", "z"))), InvalidValue, "along z"),
        ("experiment-mode-type", lambda: Experiment(mode=3), InvalidType, "mode must be one of"),
        ("experiment-mode-typo", lambda: Experiment(mode="continous"), InvalidValue, "did you mean 'continuous'"),
        ("experiment-T-negative", lambda: Experiment(T=-1.0), InvalidValue, "must be > 0"),
        ("experiment-T-string", lambda: Experiment(T="0.001"), InvalidType, "is not a number"),
        ("experiment-horizon-nan", lambda: Experiment(horizon=math.nan), InvalidValue, "is NaN"),
        ("experiment-delay-string", lambda: Experiment(delay="no"), InvalidType, "true or false"),
        ("experiment-seed-negative", lambda: Experiment(noise_seed=-1), InvalidValue, "noise_seed"),
        ("experiment-seed-float", lambda: Experiment(noise_seed=1.0), InvalidType, "noise_seed must be an integer"),
        ("experiment-step-string", lambda: Experiment(step="5"), InvalidType, "step must be numbers"),
        ("experiment-initial-list", lambda: Experiment(initial_joints=[0.5]), InvalidType, "initial_joints"),
        ("experiment-model-error-string", lambda: Experiment(model_error={"m2": "big"}), InvalidType, "'big'"),
        ("experiment-circle-axes", lambda: Experiment(circle_axes=("x", "x")), InvalidValue, "two different"),
        ("experiment-torque-zero", lambda: Experiment(torque_limit=0.0), InvalidValue, "torque_limit must be > 0"),
        ("gains-inf", lambda: Gains.of(np.inf, 10, 0), InvalidValue, "Kp must be finite"),
        ("gains-string", lambda: Gains.of("40", 10, 0), InvalidType, "Kp must be numbers"),
        ("gains-ambiguous-vector", lambda: Gains.of(np.linspace(10, 40, 3), 10, 0), InvalidValue, "(n, 1) column"),
        ("gains-1d-constructor", lambda: Gains(np.array([40.0, 40]), np.array([10.0, 10]), np.array([0.0, 0])),
         InvalidValue, "(n_designs, m)"),
        ("gains-row-mismatch", lambda: Gains.of(np.ones((2, 2)), np.ones((3, 2)), 0), InvalidValue, "different numbers"),
        ("gains-routh", lambda: Gains.of(40, 10, 900).check(), InvalidValue, "Routh"),
        ("grey-one-design", lambda: grey_relational_grades({"Kp": [0.1]}), InvalidValue, "at least 2"),
        ("grey-zeta", lambda: grey_relational_grades({"Kp": [0.1, 0.2]}, zeta=2.0), InvalidValue, "zeta"),
        ("grey-negative", lambda: grey_relational_grades({"Kp": [0.1, -0.2]}), InvalidValue, "x_j must be > 0"),
        ("model-error-spec", lambda: parse_model_error("m2=abc", ("m2",), {"m2": "mass"}), InvalidValue, "not a number"),
        ("simulate-flag-string", lambda: oscarm.simulate(Experiment(horizon=0.01), allow_unstable="no"), InvalidType,
         "allow_unstable must be true or false"),
        ("compile-model-flag-string", lambda: oscarm.compile_model(parametric="no"), InvalidType,
         "parametric must be true or false"),
        ("simulator-params-int", lambda: oscarm.Simulator(Experiment(), 5), InvalidType, "must be a path"),
        ("simulate-nthreads", lambda: oscarm.simulate(Experiment(horizon=0.01), nthreads=10**5), InvalidValue,
         "nthreads must be an integer between 1 and"),
        ("simulate-substeps", lambda: oscarm.simulate(Experiment(horizon=0.01, dt=1e-5)), InvalidValue,
         "exceeds 64"),
        ("grey-families-list", lambda: grey_relational_grades([0.1, 0.2]), InvalidType, "families is a mapping"),
        ("grey-x-strings", lambda: grey_relational_grades({"Kp": ["0.1", "0.2"]}), InvalidType, "sequence of numbers"),
        ("grey-zeta-string", lambda: grey_relational_grades({"Kp": [0.1, 0.2]}, zeta="0.5"), InvalidType,
         "is not a number"),
        ("grey-gains-short", lambda: grey_relational_grades({"Kp": [0.1, 0.2]}, {"Kp": [{"Kp": 1.0}]}), InvalidValue,
         "1 gains entries for 2 x_j"),
        ("grey-diverged-short", lambda: grey_relational_grades({"Kp": [0.1, 0.2]}, diverged={"Kp": [True]}),
         InvalidValue, "1 diverged entries for 2 x_j"),
        ("simulate-experiment-dict", lambda: oscarm.simulate({"horizon": 1.0}), InvalidType,
         "experiment is an Experiment (got dict)"),
        ("model-q-strings", lambda: oscarm.compile_model().M(["0", "0.5", "0.5"]), InvalidType,
         "q must be an array of real numbers"),
        ("model-q-complex", lambda: oscarm.compile_model().M(np.array([0, 0.5, 0.5j])), InvalidType,
         "real numbers (got complex128)"),
        ("model-batch-out-none", lambda: oscarm.compile_model().batch("M", np.zeros((2, 3)), out=None), InvalidType,
         "out is a list or tuple of 1 output array(s)"),
    ]


API_CASES = _api_cases()


@pytest.mark.parametrize("call, cls, fragment", [c[1:] for c in API_CASES], ids=[c[0] for c in API_CASES])
def test_api_bad_input(call, cls, fragment):
    with pytest.raises(cls) as info:
        call()
    assert fragment in str(info.value)
    assert len(str(info.value).splitlines()) == 1
    assert isinstance(info.value, OscarmError)


def test_the_table_covers_at_least_80_classes():
    """Issue 11's floor: 80 classes of bad input across the CLI and the API."""
    ids = [c[0] for c in CLI_CASES] + [c[0] for c in API_CASES]
    assert len(ids) == len(set(ids))
    assert len(ids) >= 80


def test_a_utf8_bom_csv_is_read(tmp_path, capsys):
    """Excel's CSV export starts with a byte-order mark: the header is still family,gain,value,x_j."""
    path = tmp_path / "excel.csv"
    path.write_bytes(b"\xef\xbb\xbf" + GOOD_CSV.encode())
    code, out, err = run_cli(["gra", str(path), "--json"], capsys)
    assert code == 0, err
    assert '"Kp"' in out


def test_an_unexpected_exception_is_an_internal_error(monkeypatch, capsys):
    """A bug (not bad input) is one line with exit status 70, and the traceback on request."""
    import oscarm.cli as cli

    def broken(args):
        raise KeyError("oops")

    monkeypatch.setattr(cli, "cmd_clean", broken)  # main() builds its parser on each call
    code, out, err = run_cli(["clean"], capsys)
    assert code == 70
    assert err.strip().splitlines() == ["oscarm: internal error: KeyError: 'oops' (OSCARM_DEBUG=1 shows the traceback)"]
    monkeypatch.setenv("OSCARM_DEBUG", "1")
    with pytest.raises(KeyError):
        cli.main(["clean"])


def test_an_internal_error_exits_70_like_any_bug(monkeypatch, capsys):
    import oscarm.cli as cli
    from oscarm.errors import InternalError

    def inconsistent(args):
        raise InternalError("a state never reached")

    monkeypatch.setattr(cli, "cmd_clean", inconsistent)
    code, out, err = run_cli(["clean"], capsys)
    assert code == 70 and err.startswith("oscarm: internal error: InternalError: a state never reached")


def test_numpy_scalars_are_the_values_they_hold():
    from oscarm.experiment import Experiment

    e = Experiment(delay=np.True_, horizon=np.int64(1), noise_seed=np.int64(3), dls_damping=np.float32(0.5))
    assert e.delay is True and e.horizon == 1 and e.noise_seed == 3 and e.dls_damping == 0.5


def test_a_staging_folder_of_another_output_is_not_swept(tmp_path):
    """--out res must not take .oscarm-out-res-99999-<pid>-<x>, the live staging of --out res-99999."""
    import os

    from oscarm.runtime.output import write_outputs

    live = tmp_path / f".oscarm-out-res-99999-{os.getpid()}-abcd"
    live.mkdir()
    write_outputs(tmp_path / "res", {"a.txt": lambda path: path.write_text("x")})
    assert live.exists()


def test_an_os_error_is_a_one_line_error(monkeypatch, capsys, tmp_path):
    """An OSError the user can mend (here: a full disk while writing) is exit 2, one line."""
    import oscarm.cli as cli

    def full(args):
        raise OSError(28, "No space left on device", str(tmp_path / "x.csv"))

    monkeypatch.setattr(cli, "cmd_clean", full)
    code, out, err = run_cli(["clean"], capsys)
    assert code == 2
    assert err.strip().splitlines() == [f"oscarm: error: {tmp_path / 'x.csv'}: No space left on device"]
