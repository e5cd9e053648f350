"""What real URDFs contain: continuous joints, URDF damping and friction, placeholder limits,
and files found through $(find NAME) or package://NAME/ without ROS."""

from __future__ import annotations

import warnings

import numpy as np
import pinocchio as pin
import pytest
from test_bad_input import XACRO, assert_one_line_error, run_cli, write_model

import oscarm
from oscarm import OscarmError
from oscarm.errors import OscarmWarning
from oscarm.experiment import Experiment
from oscarm.generation import generate
from oscarm.simulation import Simulator
from oscarm.urdf import load_description

THETA2 = '<joint name="theta2" type="revolute">'
THETA2_LIMIT = '<limit lower="${-pi}" upper="${pi}" effort="100" velocity="20"/>'


def _theta2(text: str, joint: str = THETA2, limit: str | None = None) -> str:
    """The default xacro with theta2's opening tag (and, optionally, its limit) replaced."""
    start = text.index(THETA2)
    tail = text[start:]
    if limit is not None:
        tail = tail.replace(THETA2_LIMIT, limit, 1)
    return text[:start] + tail.replace(THETA2, joint, 1)


def test_a_continuous_joint_is_one_angle_without_limits(tmp_path):
    """The reference is Pinocchio's own reading of the URDF: an unbounded revolute joint with
    two coordinates (cos, sin) and one velocity; oscarm's one angle maps to it."""
    text = _theta2(XACRO.read_text(), '<joint name="theta2" type="continuous">', "")
    params = write_model(tmp_path, text)
    description = load_description(params)
    assert description.nq == 3 and description.continuous_joints == ("theta2",)
    model = description.pinocchio_model()
    assert np.isinf(model.lowerPositionLimit[2]) and np.isinf(model.upperPositionLimit[2])
    reference = pin.buildModelFromXML(description.urdf_xml)
    reference.gravity.linear = 9.81 * np.array([0.0, -1.0, 0.0])
    assert reference.nq == 4 and reference.nv == 3
    compiled = oscarm.compile_model(params)
    data = reference.createData()
    for q in (np.array([0.01, 0.4, 2.9]), np.array([-0.02, -1.2, 7.5])):
        v = np.array([0.1, -0.3, 0.8])
        q_pin = np.array([q[0], q[1], np.cos(q[2]), np.sin(q[2])])
        M = pin.crba(reference, data, q_pin)
        np.testing.assert_allclose(compiled.M(q), np.triu(M) + np.triu(M, 1).T, rtol=0, atol=1e-12)
        np.testing.assert_allclose(compiled.nle(q, v), pin.nonLinearEffects(reference, data, q_pin, v), rtol=0, atol=1e-12)
    # No limit to leave: a start beyond pi runs.
    result = Simulator(Experiment(initial_joints={"theta2": 3.5}, horizon=0.5), params).run()
    assert not result.summary()["diverged"]


def test_urdf_damping_enters_D(tmp_path):
    text = XACRO.read_text().replace(THETA2_LIMIT, THETA2_LIMIT + '\n    <dynamics damping="0.3"/>', 1)
    params = write_model(tmp_path, text)
    assert load_description(params).joint_damping == {"theta1": 0.3}
    for parametric in (False, True):
        D = oscarm.compile_model(params, parametric=parametric).D()
        np.testing.assert_array_equal(D, np.diag([2.0, 0.3, 0.0]))  # Cb = 2 on the base, the URDF's 0.3 on theta1


def test_a_dampers_entry_replaces_the_urdf_damping_of_its_joint(tmp_path):
    """A URDF's damping one cannot edit (a wrist's, which limits RK4's step) is lowered or removed
    by naming the joint in [dampers]: the parameter's value stands, the URDF's is not added."""
    text = XACRO.read_text().replace(THETA2_LIMIT, THETA2_LIMIT + '\n    <dynamics damping="0.3"/>', 1)

    def replaced(s):
        return s.replace('x_b = "Cb"', 'x_b = "Cb"\ntheta1 = "D1"') + (
            '\n[parameters.D1]\nvalue = 0.05\nunit = "N*m*s/rad"\nkind = "damping"\nsource = "assumption"\n')

    params = write_model(tmp_path, text, replaced)
    assert load_description(params).joint_damping == {}
    for parametric in (False, True):
        D = oscarm.compile_model(params, parametric=parametric).D()
        np.testing.assert_array_equal(D, np.diag([2.0, 0.05, 0.0]))


def test_an_unphysical_inertia_fixed_to_the_root_is_warned_and_changes_nothing(tmp_path):
    """A weightless part of the fixed base with an inertia that is not positive semi-definite
    (TIAGo's antennas): it never moves, so the model builds with a warning naming it, and its
    M equals the model's without it (Pinocchio's own, at a random state); on a moving link the
    same inertia is refused (tests/test_reliability_inputs.py)."""
    antenna = ('<link name="antenna"><inertial><mass value="1e-6"/><inertia ixx="1e-9" ixy="1e-7" ixz="0" iyy="1e-9" '
               'iyz="0" izz="1e-9"/></inertial></link>\n  <joint name="antenna_joint" type="fixed"><parent link="world"/>'
               '<child link="antenna"/><origin xyz="0 0.1 0"/></joint>\n  <link name="world"/>')
    params = write_model(tmp_path, XACRO.read_text().replace('<link name="world"/>', antenna, 1))
    with pytest.warns(OscarmWarning, match=r"link 'antenna' has an inertia matrix with eigenvalue -9.9e-08, which is not "
                                           r"physical; it is fixed to the root"):
        model = oscarm.compile_model(params)
    plain = load_description().pinocchio_model()
    q = np.random.default_rng(3).uniform(-1, 1, 3)
    np.testing.assert_allclose(model.M(q), pin.crba(plain, plain.createData(), q), rtol=1e-12, atol=1e-14)


def test_an_unphysical_inertia_on_a_moving_link_is_refused_or_repaired_by_name(tmp_path, capsys):
    """The same antenna on the carriage, which moves: refused with the way out; with
    urdf_inertia = "repair" its matrix is the nearest positive semi-definite one (eigenvalues
    1e-9 + 1e-7 and 1e-9 kept, -9.9e-8 set to 0), said by name, and the model builds."""
    antenna = ('<link name="antenna"><inertial><mass value="1e-6"/><inertia ixx="1e-9" ixy="1e-7" ixz="0" iyy="1e-9" '
               'iyz="0" izz="1e-9"/></inertial></link>\n  <joint name="antenna_joint" type="fixed"><parent link="base"/>'
               '<child link="antenna"/><origin xyz="0 0.1 0"/></joint>\n  <link name="base">')
    text = XACRO.read_text().replace('<link name="base">', antenna, 1)
    refused = write_model(tmp_path, text)
    assert_one_line_error(*run_cli(["generate", "--params", str(refused)], capsys),
                          "link 'antenna' has an inertia matrix with eigenvalue -9.9e-08", 'urdf_inertia = "repair"')
    (tmp_path / "repaired").mkdir()
    repaired = write_model(tmp_path / "repaired", text, lambda s: s.replace(
        'task_axes = ["x", "y"]', 'task_axes = ["x", "y"]\nurdf_inertia = "repair"', 1))
    with pytest.warns(OscarmWarning, match=r'replaced by the nearest ones that are \(urdf_inertia = "repair"; least '
                                           r'eigenvalue before\): antenna \(-9.9e-08\)'):
        description = load_description(repaired)
    inertial = next(link for link in description.robot.robot.links if link.name == "antenna").inertial
    values = np.linalg.eigvalsh(np.asarray(inertial.inertia, dtype=float))
    np.testing.assert_allclose(values, [0.0, 1e-9, 1.01e-7], atol=1e-22)


def test_urdf_friction_is_refused_by_name(tmp_path, capsys):
    text = XACRO.read_text().replace(THETA2_LIMIT, THETA2_LIMIT + '\n    <dynamics damping="0.0" friction="0.2"/>', 1)
    params = write_model(tmp_path, text)
    assert_one_line_error(*run_cli(["generate", "--params", str(params)], capsys),
                          "joint 'theta1' has URDF friction 0.2: oscarm models viscous damping only")


@pytest.mark.filterwarnings("ignore::oscarm.errors.OscarmWarning")
def test_urdf_friction_can_be_left_out_by_name(tmp_path, capsys):
    """For a URDF one cannot edit (the xArm's): urdf_friction = "ignore" builds the model
    without the Coulomb friction, says so on stderr, and changes nothing else: every term equals
    that of the same URDF without the friction attribute."""
    def model(folder, dynamics):
        folder.mkdir()
        text = XACRO.read_text().replace(THETA2_LIMIT, THETA2_LIMIT + f"\n    {dynamics}", 1)
        return write_model(folder, text, lambda s: s.replace("task_axes =", 'urdf_friction = "ignore"\ntask_axes =', 1))

    params = model(tmp_path / "friction", '<dynamics damping="0.3" friction="0.2"/>')
    reference = model(tmp_path / "none", '<dynamics damping="0.3"/>')
    with pytest.warns(OscarmWarning, match="URDF friction left out of the model .* on theta1"):
        description = load_description(params)
    assert description.ignored_friction == {"theta1": 0.2}
    compiled, plain = oscarm.compile_model(params), oscarm.compile_model(reference)
    q, v = np.array([0.01, 0.4, -1.1]), np.array([0.1, -0.3, 0.8])
    for name in ("M", "g", "K", "D", "J", "tip"):
        args = {"M": (q,), "g": (q,), "K": (), "D": (), "J": (q,), "tip": (q,)}[name]
        np.testing.assert_array_equal(getattr(compiled, name)(*args), getattr(plain, name)(*args))
    np.testing.assert_array_equal(compiled.nle(q, v), plain.nle(q, v))
    np.testing.assert_array_equal(compiled.D(), np.diag([2.0, 0.3, 0.0]))  # the URDF damping stays
    code, _, err = run_cli(["generate", "--params", str(params)], capsys)
    assert code == 0 and err.strip() == (f"oscarm: warning: {tmp_path / 'friction' / 'model.urdf.xacro'}: URDF friction "
                                         'left out of the model (urdf_friction = "ignore") on theta1')


@pytest.mark.parametrize("edit, fragment", [
    (lambda s: s.replace('task_axes =', 'urdf_friction = "keep"\ntask_axes =', 1),
     "unknown [model] urdf_friction 'keep'; one of refuse, ignore"),
    (lambda s: s.replace('task_axes =', 'tip_link = "tip"\ntask_axes =', 1),
     "unknown key in [model] 'tip_link'"),
])
def test_model_table_keys_are_checked(edit, fragment, tmp_path, capsys):
    params = write_model(tmp_path, None, edit)
    assert_one_line_error(*run_cli(["generate", "--params", str(params)], capsys), fragment)


def test_a_tip_link_named_like_a_joint(tmp_path, capsys):
    """The SO-100 has a link ``gripper`` and a joint ``gripper`` leaving it: the tip frame is the
    link's. Here link2 and a fixed joint ``link2`` at the end of it (a2 = 0.2 m further)."""
    params = write_model(tmp_path, XACRO.read_text().replace('<joint name="tip_joint"', '<joint name="link2"', 1),
                         lambda s: s.replace('tip_frame = "tip"', 'tip_frame = "link2"'))
    description = load_description(params)
    model = description.pinocchio_model()
    data = model.createData()
    q = np.array([0.01, 0.4, -1.1])
    pin.framesForwardKinematics(model, data, q)
    frames = {f.type: data.oMf[i].translation[:2].copy() for i, f in enumerate(model.frames) if f.name == "link2"}
    assert set(frames) == {pin.FrameType.BODY, pin.FrameType.FIXED_JOINT}
    assert np.linalg.norm(frames[pin.FrameType.BODY] - frames[pin.FrameType.FIXED_JOINT]) == pytest.approx(0.2)
    np.testing.assert_allclose(oscarm.compile_model(params).tip(q), frames[pin.FrameType.BODY], rtol=0, atol=1e-14)
    code, out, err = run_cli(["verify", "--params", str(params), "--samples", "5", "--json"], capsys)
    assert code == 0, err


def test_placeholder_limits_are_no_limit_with_a_warning(tmp_path, capsys):
    text = _theta2(XACRO.read_text(), limit='<limit lower="0" upper="0" effort="100" velocity="20"/>')
    params = write_model(tmp_path, text)
    with pytest.warns(OscarmWarning, match="joint 'theta2' has limits lower = upper, read as no limit"):
        description = load_description(params)
    assert np.isinf(description.pinocchio_model().upperPositionLimit[2])
    code, out, err = run_cli(["simulate", "--params", str(params), "--horizon", "0.5", "--json"], capsys)
    assert code == 0 and err.strip().startswith("oscarm: warning: ") and "read as no limit" in err
    assert len(err.strip().splitlines()) == 1
    assert '"diverged": false' in out  # was "diverged at t = 0", with no reason
    code, out, err = run_cli(["simulate", "--params", str(params), "--horizon", "0.5", "--quiet"], capsys)
    assert code == 0 and err == ""


def _package(prefix, name: str = "my_arm_description"):
    """A package with the default xacro in an install prefix laid out as ament's."""
    share = prefix / "share" / name
    (share / "urdf").mkdir(parents=True)
    (share / "urdf" / "arm.urdf.xacro").write_text(XACRO.read_text())
    return share


WRAPPER = """<?xml version="1.0"?>
<robot name="wrapped" xmlns:xacro="http://www.ros.org/wiki/xacro">
  <xacro:include filename="{include}"/>
</robot>
"""


@pytest.mark.parametrize("include", ["$(find my_arm_description)/urdf/arm.urdf.xacro",
                                     "package://my_arm_description/urdf/arm.urdf.xacro"])
def test_files_found_through_installed_packages(include, tmp_path, monkeypatch):
    """$(find NAME) and package://NAME/ resolve through $AMENT_PREFIX_PATH (and cmeel's prefix),
    and enter the hash by content: the same package in another prefix is the same build."""
    root = tmp_path / "gen"
    _package(tmp_path / "prefix_a")
    _package(tmp_path / "prefix_b")
    wrapper_text = WRAPPER.format(include=include)
    (tmp_path / "model").mkdir()
    params = write_model(tmp_path / "model", wrapper_text)
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(tmp_path / "prefix_a"))
    first = generate(load_description(params), root=root)
    direct = load_description()
    np.testing.assert_array_equal(oscarm.runtime.load(first).M(np.array([0.0, 0.3, 0.9])),
                                  oscarm.runtime.load(generate(direct, root=root)).M(np.array([0.0, 0.3, 0.9])))
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(tmp_path / "prefix_b"))
    assert generate(load_description(params), root=root).folder == first.folder


def test_a_missing_package_is_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(tmp_path))
    params = write_model(tmp_path, WRAPPER.format(include="$(find no_such_package)/urdf/arm.urdf.xacro"))
    assert_one_line_error(*run_cli(["generate", "--params", str(params)], capsys),
                          "cannot find package 'no_such_package'", "AMENT_PREFIX_PATH")


def test_the_warning_machinery_is_quiet_for_good_models():
    with warnings.catch_warnings():
        warnings.simplefilter("error", OscarmWarning)
        load_description()
    with pytest.raises(OscarmError):
        load_description(None, {"m1": -1})


def test_torque_limits_per_actuator_and_from_the_urdf(capsys):
    """One limit for all, one per actuator (the base's force unlimited here), or the URDF's
    effort limits: the applied efforts stay inside, and "urdf" is the explicit tuple."""
    from oscarm.simulation import simulate

    experiment = Experiment(horizon=0.5, step=(0.05, -0.08))
    free = simulate(experiment)
    per = simulate(Experiment(horizon=0.5, step=(0.05, -0.08), torque_limit=(np.inf, 1.2, 0.35)))
    # (Saturated, CCTC no longer linearises the loop and this design later leaves its bounds;
    # until then the efforts sit at their limits.)
    tau, free_peak = per.tau[0], np.abs(free.tau[0]).max(axis=0)
    assert free_peak[1] > 1.2 and free_peak[2] > 0.35  # unlimited, the joints need more
    assert np.nanmax(np.abs(tau[:, 1])) == 1.2 and np.nanmax(np.abs(tau[:, 2])) == 0.35
    assert np.nanmax(np.abs(tau[:, 0])) > 20.0  # the base's force is not limited
    urdf = simulate(Experiment(horizon=0.5, step=(0.05, -0.08), torque_limit="urdf"))
    explicit = simulate(Experiment(horizon=0.5, step=(0.05, -0.08), torque_limit=(1000.0, 100.0, 100.0)))
    np.testing.assert_array_equal(urdf.tau, explicit.tau)
    assert urdf.experiment.torque_limit == (1000.0, 100.0, 100.0)
    code, out, err = run_cli(["simulate", "--json", "--horizon", "0.2", "--torque-limit", "inf,3,1"], capsys)
    assert code == 0, err
    code, out, err = run_cli(["simulate", "--json", "--horizon", "0.2", "--torque-limit", "urdf"], capsys)
    assert code == 0, err


@pytest.mark.parametrize("limit, fragment", [
    ("1,2", "torque_limit needs one value for all actuators or 3 (one per actuator in model order), got 2"),
    ("abc", "--torque-limit expects N, N1,...,Nk"),
    ("0,1,1", "torque_limit must be > 0"),
])
def test_bad_torque_limits(limit, fragment, capsys):
    assert_one_line_error(*run_cli(["simulate", "--torque-limit", limit], capsys), fragment)


MIMIC = """<?xml version="1.0"?>
<robot name="mimic_arm" xmlns:xacro="http://www.ros.org/wiki/xacro">
  <xacro:arg name="a1" default=""/><xacro:arg name="a2" default=""/>
  <xacro:arg name="m1" default=""/><xacro:arg name="m2" default=""/><xacro:arg name="Mb" default=""/>
  <xacro:arg name="x_b_range" default=""/>
  <link name="world"/>
  <joint name="x_b" type="prismatic"><parent link="world"/><child link="base"/><axis xyz="0 1 0"/>
    <limit lower="-0.5" upper="0.5" effort="1000" velocity="10"/></joint>
  <link name="base"><inertial><mass value="$(arg Mb)"/>
    <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial></link>
  <joint name="theta1" type="revolute"><parent link="base"/><child link="link1"/><axis xyz="0 0 1"/>
    <limit lower="-3.1" upper="3.1" effort="100" velocity="20"/></joint>
  <link name="link1"><inertial><origin xyz="$(arg a1) 0 0"/><mass value="$(arg m1)"/>
    <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial></link>
  <joint name="theta2" type="revolute"><parent link="link1"/><child link="link2"/><origin xyz="$(arg a1) 0 0"/>
    <axis xyz="0 0 1"/><limit lower="-3.1" upper="3.1" effort="100" velocity="20"/>{dynamics}</joint>
  <link name="link2"><inertial><origin xyz="$(arg a2) 0 0"/><mass value="$(arg m2)"/>
    <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial></link>
  <joint name="theta3" type="revolute"><parent link="link2"/><child link="link3"/><origin xyz="$(arg a2) 0 0"/>
    <axis xyz="0 0 1"/><limit lower="-3.1" upper="3.1" effort="100" velocity="20"/>
    <mimic joint="{leader}" multiplier="0.5" offset="0.1"/>{dynamics}</joint>
  <link name="link3"><inertial><origin xyz="0.1 0 0"/><mass value="0.2"/>
    <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/></inertial></link>
  <joint name="tip_joint" type="fixed"><parent link="link3"/><child link="tip"/><origin xyz="0.15 0 0"/></joint>
  <link name="tip"/>
</robot>
"""


def test_a_mimic_joint_has_no_coordinate(tmp_path, capsys):
    """theta3 = 0.5 theta2 + 0.1: three coordinates; the generated code equals Pinocchio's numeric
    mimic model (verify: M, nle, rnea, J, ...; the Coriolis matrix from the all-joints model, as
    Pinocchio 4.1's mimic C and J-dot are wrong), URDF damping on the mimic joint included."""
    params = write_model(tmp_path, MIMIC.format(leader="theta2", dynamics='<dynamics damping="0.05"/>'))
    description = load_description(params)
    assert description.joint_names == ("x_b", "theta1", "theta2") and description.structure.mimic == ((3, 2, 0.5, 0.1),)
    # theta2's damping, plus theta3's reaching theta2 through the scaling, squared.
    np.testing.assert_allclose(oscarm.compile_model(params).D(), np.diag([2.0, 0.0, 0.05 + 0.25 * 0.05]), atol=1e-15)
    code, out, err = run_cli(["verify", "--params", str(params), "--samples", "10", "--json"], capsys)
    assert code == 0, [c for c in __import__("json").loads(out)["checks"] if not c["passed"]]
    result = Simulator(Experiment(mode="continuous", horizon=0.5), params).run()
    assert not result.summary()["diverged"] and result.q.shape[-1] == 3


def test_a_chain_of_mimic_joints_is_refused(tmp_path, capsys):
    text = MIMIC.format(leader="theta2", dynamics="").replace(
        '<joint name="theta2" type="revolute"><parent link="link1"/><child link="link2"/><origin xyz="$(arg a1) 0 0"/>\n'
        '    <axis xyz="0 0 1"/><limit lower="-3.1" upper="3.1" effort="100" velocity="20"/>',
        '<joint name="theta2" type="revolute"><parent link="link1"/><child link="link2"/><origin xyz="$(arg a1) 0 0"/>\n'
        '    <axis xyz="0 0 1"/><limit lower="-3.1" upper="3.1" effort="100" velocity="20"/><mimic joint="theta1"/>')
    params = write_model(tmp_path, text)
    assert_one_line_error(*run_cli(["generate", "--params", str(params)], capsys),
                          "joint 'theta3' mimics 'theta2', itself a mimic joint")


def test_a_massless_link_on_a_mimic_joint_is_read_as_moved_with_its_leader(tmp_path):
    """The inertia check is on the model's coordinates (S^T M S): a massless link3 on the mimic
    theta3 leaves theta2 with link2's inertia, so the model is read (M regular); with link2's
    mass on theta2's axis too, theta2 moves nothing and is refused by name."""
    massless_link3 = MIMIC.format(leader="theta2", dynamics="").replace(
        '<mass value="0.2"/>\n    <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/>',
        '<mass value="0"/>\n    <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/>')
    assert massless_link3 != MIMIC.format(leader="theta2", dynamics="")
    description = load_description(write_model(tmp_path, massless_link3))
    M = oscarm.compile_model(description.params).M(np.array([0.0, 0.3, 0.4]))
    assert np.linalg.eigvalsh(M).min() > 0
    on_axis = massless_link3.replace('<link name="link2"><inertial><origin xyz="$(arg a2) 0 0"/>',
                                     '<link name="link2"><inertial><origin xyz="0 0 0"/>')
    assert on_axis != massless_link3
    (tmp_path / "on_axis").mkdir()
    with pytest.raises(OscarmError, match="joint 'theta2' moves no inertia"):
        load_description(write_model(tmp_path / "on_axis", on_axis))


def _locking(table: str):
    """A parameter-file edit: the default file without its [initial] pose, and ``table`` as [locked]."""
    def edit(text: str) -> str:
        kept = [line for line in text.splitlines() if not line.startswith(("theta1 = 0.785", "theta2 = 1.57"))]
        return "\n".join(kept) + f"\n[locked]\n{table}\n"
    return edit


def _reduced(description, locked: dict):
    """Pinocchio's own reduced model (buildReducedModel) of an unlocked description with the
    joints ``locked`` held at their values: the independent reference for [locked]."""
    model = description.pinocchio_model()
    q_ref = pin.neutral(model)
    ids = []
    for name, value in locked.items():
        jid = model.getJointId(name)
        q_ref[model.joints[jid].idx_q] = value
        ids.append(jid)
    return pin.buildReducedModel(model, ids, q_ref)


@pytest.mark.parametrize("kind", ["revolute", "prismatic"])
def test_a_locked_joint_is_a_fixed_joint_at_its_value(kind, tmp_path):
    """[locked] theta2 = 0.4 (rad, or m on a prismatic theta2): the model loses that coordinate,
    and M, nle and the tip equal Pinocchio's buildReducedModel of the unlocked model at random
    states, to 1e-12."""
    text = XACRO.read_text()
    if kind == "prismatic":
        text = text.replace(THETA2, '<joint name="theta2" type="prismatic">', 1)
    free = write_model(tmp_path, text)
    (tmp_path / "locked").mkdir()
    locked = write_model(tmp_path / "locked", text, _locking("theta2 = 0.4"))
    description = load_description(locked)
    assert description.joint_names == ("x_b", "theta1")
    reduced = _reduced(load_description(free), {"theta2": 0.4})
    data = reduced.createData()
    compiled = oscarm.compile_model(locked)
    rng = np.random.default_rng(11)
    for _ in range(3):
        q, v = rng.uniform(-0.4, 0.4, 2), rng.uniform(-1, 1, 2)
        np.testing.assert_allclose(compiled.M(q), pin.crba(reduced, data, q), rtol=1e-12, atol=1e-13)
        np.testing.assert_allclose(compiled.nle(q, v), pin.nonLinearEffects(reduced, data, q, v), rtol=1e-12, atol=1e-12)
        pin.framesForwardKinematics(reduced, data, q)
        tip = data.oMf[reduced.getFrameId("tip")].translation
        np.testing.assert_allclose(compiled.tip(q), tip[[0, 1]], rtol=1e-12, atol=1e-13)


def test_a_locked_leader_locks_its_mimic_joint(tmp_path):
    """theta3 = 0.5 theta2 + 0.1 with theta2 locked at 0.6: theta3 is locked at 0.4 with it (the
    reduced model of both, Pinocchio's); naming theta3 itself is refused."""
    free = write_model(tmp_path, MIMIC.format(leader="theta2", dynamics=""))
    (tmp_path / "locked").mkdir()
    locked = write_model(tmp_path / "locked", MIMIC.format(leader="theta2", dynamics=""),
                         _locking("theta2 = 0.6"))
    assert load_description(locked).joint_names == ("x_b", "theta1")
    model = load_description(free).pinocchio_model(mimic=False)
    q_ref = pin.neutral(model)
    for name, value in (("theta2", 0.6), ("theta3", 0.5 * 0.6 + 0.1)):
        q_ref[model.joints[model.getJointId(name)].idx_q] = value
    reduced = pin.buildReducedModel(model, [model.getJointId("theta2"), model.getJointId("theta3")], q_ref)
    (tmp_path / "both").mkdir()
    both = write_model(tmp_path / "both", MIMIC.format(leader="theta2", dynamics=""),
                       _locking("theta2 = 0.6\ntheta3 = 0.4"))
    with pytest.raises(OscarmError, match=r"names 'theta3', a mimic joint: it is locked with theta2, which \[locked\] "
                                          r"names: remove its line"):
        load_description(both)
    (tmp_path / "follower").mkdir()
    follower = write_model(tmp_path / "follower", MIMIC.format(leader="theta2", dynamics=""), _locking("theta3 = 0.4"))
    with pytest.raises(OscarmError, match=r"names 'theta3', a mimic joint: lock the joint it follows \(theta2\)"):
        load_description(follower)
    q = np.array([0.01, 0.3])
    np.testing.assert_allclose(oscarm.compile_model(locked).M(q), pin.crba(reduced, reduced.createData(), q),
                               rtol=1e-12, atol=1e-13)


@pytest.mark.parametrize("table, fragment", [
    ("theta_2 = 0.1", "[locked] names 'theta_2', which is not a joint (did you mean 'theta2'?)"),
    ("x_b = 0.0", "[locked] names the base joint 'x_b': the base moves on its springs"),
    ("tip_joint = 0.0", "[locked] names 'tip_joint', a fixed joint: only revolute, continuous and prismatic"),
    ("theta2 = 4.0", "[locked] puts theta2 at 4, outside its limits [-3.14159, 3.14159]"),
    (None, "[locked] and [initial] both name 'theta1'"),
    ("damped", "[locked] and [dampers] both name 'theta2': a locked joint does not move"),
])
def test_bad_locks_are_one_line(table, fragment, tmp_path, capsys):
    if table == "damped":
        def edit(s):
            return _locking("theta2 = 0.1")(s.replace('x_b = "Cb"', 'x_b = "Cb"\ntheta2 = "Cb"', 1))
    else:
        edit = _locking(table) if table else (lambda s: s + "\n[locked]\ntheta1 = 0.1\n")  # the file's [initial] stays
    params = write_model(tmp_path, params_edit=edit)
    assert_one_line_error(*run_cli(["generate", "--params", str(params)], capsys), fragment)
