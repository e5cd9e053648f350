"""From a parameter set to a checked URDF and a numeric Pinocchio model.

xacro expands the parameterised model with the parameter file's values; yourdfpy loads the
result and checks its structure (supported joint types, the base joint, the tip frame);
Pinocchio builds the numeric model, which is both the source of the model's structure for the
symbolic derivation and the numeric reference that the tests compare the compiled code with.
"""

from __future__ import annotations

import io
import logging
import xml.parsers.expat
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Mapping
from xml.etree import ElementTree

import numpy as np

from oscarm.checks import nearest
from oscarm.errors import InvalidValue, OscarmError, file_problem, warn
from oscarm.urdf.packages import resolving_packages
from oscarm.urdf.params import AXES, ParameterSet, load_parameters

#: URDF joint types oscarm models; every other type is refused by name. A continuous joint is a
#: revolute joint without position limits, with one angle coordinate (nq = nv), not Pinocchio's
#: two-coordinate unbounded joint (cos, sin): the controller integrates the angle like any other.
SUPPORTED_URDF_JOINTS = ("revolute", "continuous", "prismatic", "fixed")
#: The finite stand-in for a continuous joint's missing limits while Pinocchio parses the URDF
#: (urdfdom reads no infinity); the model's limits are set to infinity afterwards.
_UNBOUNDED = 1e300
#: A placement's rotation entry at most this far from 0 (4 ulp of 1) is the floating-point
#: residue of a right-angle rpy (the Panda's rpy-to-matrix conversion leaves 2.2e-16 where the
#: rotation has exact zeros), not data: read as 0, so the derived code skips the products by it
#: (the Panda's ABA: a quarter fewer operations). A right angle printed to 14 digits or fewer
#: leaves 3e-15 or more and stays as written (the UR5's, to 11 digits: 4.9e-12).
ROTATION_RESIDUE = 4 * np.finfo(float).eps
#: Pinocchio joint models the bridge supports (see symbolic/bridge.cpp).
BRIDGE_JOINTS = {
    "JointModelRX": "RX",
    "JointModelRY": "RY",
    "JointModelRZ": "RZ",
    "JointModelPX": "PX",
    "JointModelPY": "PY",
    "JointModelPZ": "PZ",
    "JointModelRevoluteUnaligned": "RevoluteUnaligned",
    "JointModelPrismaticUnaligned": "PrismaticUnaligned",
}
XACRO_NS = "{http://www.ros.org/wiki/xacro}"


@dataclass(frozen=True)
class Structure:
    """The joint tree of a model, as the bridge needs it (everything but the numbers).

    Attributes
    ----------
    joint_types, joint_axes, parents, joint_names : tuple
        Every moving joint, in Pinocchio's order (mimic joints included, with their own type).
    tip_parent_joint : int
    tip_frame : str
    mimic : tuple of (int, int, float, float)
        Per mimic joint: its index and the index of the joint it follows (0-based in
        ``joint_names``), the scaling and the offset: q_mimic = scaling q_followed + offset.
    """

    joint_types: tuple[str, ...]
    joint_axes: tuple[tuple[float, ...], ...]
    parents: tuple[int, ...]
    joint_names: tuple[str, ...]
    tip_parent_joint: int
    tip_frame: str
    mimic: tuple[tuple[int, int, float, float], ...] = ()

    @property
    def coordinates(self) -> tuple[str, ...]:
        """The joints that have a coordinate of their own (all but the mimic joints), in order."""
        mimicking = {m[0] for m in self.mimic}
        return tuple(n for i, n in enumerate(self.joint_names) if i not in mimicking)

    @property
    def coordinate_types(self) -> tuple[str, ...]:
        """The bridge types of :attr:`coordinates`' joints."""
        mimicking = {m[0] for m in self.mimic}
        return tuple(t for i, t in enumerate(self.joint_types) if i not in mimicking)

    def mimic_map(self) -> tuple[np.ndarray, np.ndarray]:
        """(S, c) with q_all = S q + c: every joint's value from the model's coordinates.

        Returns
        -------
        S : ndarray, shape (n_joints, nq)
            Identity columns for the coordinates, the scaling in a mimic joint's row.
        c : ndarray, shape (n_joints,)
            The mimic joints' offsets (0 elsewhere).
        """
        coordinates = self.coordinates
        followers = {m[0]: m for m in self.mimic}
        S, c = np.zeros((len(self.joint_names), len(coordinates))), np.zeros(len(self.joint_names))
        for j, name in enumerate(self.joint_names):
            if j in followers:
                _, leader, scaling, offset = followers[j]
                S[j, coordinates.index(self.joint_names[leader])], c[j] = scaling, offset
            else:
                S[j, coordinates.index(name)] = 1.0
        return S, c


def frame_index(model, name: str) -> int:
    """Index of the frame ``name`` in a ``pinocchio.Model``: the link's (BODY) frame when a link
    and a joint share the name (the SO-100 has both a link and a joint called ``gripper``).

    Raises
    ------
    OscarmError
        If no frame has that name, or several do and none of them is a link's.
    """
    import pinocchio as pin

    matches = [i for i, frame in enumerate(model.frames) if frame.name == name]
    bodies = [i for i in matches if model.frames[i].type == pin.FrameType.BODY]
    if len(bodies) == 1:
        return bodies[0]
    if len(matches) == 1:
        return matches[0]
    if not matches:
        raise InvalidValue(f"no frame {name!r} in the model")
    raise InvalidValue(f"{len(matches)} frames are called {name!r} and none is a link's: name a link as the tip frame")


def xacro_arguments(path: Path) -> list[str]:
    """Names of the ``<xacro:arg>`` a xacro file declares, in order."""
    try:
        root = ElementTree.parse(path).getroot()
    except ElementTree.ParseError as exc:
        raise InvalidValue(f"{path}: malformed XML: {exc}") from None
    except OSError as exc:
        raise file_problem(exc, "cannot read xacro file") from None
    return [el.get("name") for el in root.iter(f"{XACRO_NS}arg")]


def expand_xacro(params: ParameterSet, includes: list[str] | None = None) -> str:
    """Expand the parameter set's xacro with its values and return the URDF text.

    Every ``<xacro:arg>`` the file declares must be a parameter of the set; values are passed
    with full double precision (``repr``). ``includes``, if given, receives the paths of the
    files the expansion read through ``<xacro:include>`` (from xacro's own record of them).
    """
    import xacro

    path = params.xacro
    declared = xacro_arguments(path)
    missing = [a for a in declared if a not in params.parameters]
    if missing:
        raise InvalidValue(
            f"{path}: xacro argument(s) {', '.join(missing)} have no parameter in {params.path}"
        )
    # Every parameter, not just the top file's arguments: files it includes declare their own.
    mappings = {name: repr(p.value) for name, p in params.parameters.items()}
    with resolving_packages():
        try:
            doc = xacro.process_file(str(path), mappings=mappings)
        except OscarmError:
            raise
        except xml.parsers.expat.ExpatError as exc:
            raise InvalidValue(f"{path}: malformed XML: {exc}") from None
        except Exception as exc:  # xacro raises bare exceptions of several types
            cause = getattr(exc, "exc", None)
            if isinstance(cause, OscarmError):  # a package not found, wrapped by xacro
                raise InvalidValue(f"{path}: {cause}") from None
            raise InvalidValue(f"{path}: xacro failed: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from None
        if includes is not None:
            # process_file empties xacro's module-level record first: all of it is this file's.
            includes.extend(str(Path(f).resolve()) for f in xacro.all_includes)
    if params.locked:
        lock_joints(doc.documentElement, params.locked, f"{params.path}: [locked]")
    if params.urdf_inertia == "repair":
        repair_inertias(doc.documentElement, str(path))
    return doc.toprettyxml(indent="  ")


_INERTIA_ENTRIES = ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")


def repair_inertias(robot, where: str) -> None:
    """Replace, in place, each link inertia of a URDF ``<robot>`` DOM element that is not
    positive semi-definite (by :func:`check_inertial`'s tolerance) by the nearest one that is:
    its negative eigenvalues set to 0 (``urdf_inertia = "repair"``), and say which links."""
    repaired = []
    for link in (e for e in robot.childNodes if getattr(e, "tagName", None) == "link"):
        for inertia in link.getElementsByTagName("inertia"):
            try:
                xx, xy, xz, yy, yz, zz = (float(inertia.getAttribute(k) or 0.0) for k in _INERTIA_ENTRIES)
            except ValueError:
                raise InvalidValue(f"{where}: link {link.getAttribute('name')!r} has an inertia entry that is not a "
                                   "number") from None
            matrix = np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]])
            if not np.all(np.isfinite(matrix)):
                continue  # refused as non-finite by check_inertial, not repaired
            values, vectors = np.linalg.eigh(matrix)
            if values.min() >= -NOT_PSD * max(1.0, float(np.abs(matrix).max())):
                continue
            fixed = vectors @ np.diag(np.clip(values, 0.0, None)) @ vectors.T
            for key, (i, j) in zip(_INERTIA_ENTRIES, ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))):
                inertia.setAttribute(key, repr(float(fixed[i, j])))
            repaired.append(f"{link.getAttribute('name')} ({values.min():.3g})")
    if repaired:
        warn(f'{where}: inertia matrices that were not positive semi-definite replaced by the nearest ones that are '
             f'(urdf_inertia = "repair"; least eigenvalue before): {", ".join(repaired)}')


#: What a joint element holds besides its parent, child and origin: dropped when it is locked.
_MOVING_JOINT_PARTS = ("axis", "limit", "dynamics", "mimic", "safety_controller", "calibration")


def lock_joints(robot, locked: Mapping[str, float], where: str) -> None:
    """Turn each joint of ``locked`` (name to value, rad or m) of a URDF ``<robot>`` DOM element
    into a fixed joint at that value, in place: its origin composed with its motion there
    (a rotation about the axis, a translation along it), so Pinocchio reads the same placements
    as its ``buildReducedModel`` would (tested). A mimic joint following a locked joint is
    locked at ``multiplier * value + offset``; naming a mimic joint itself is refused (lock its
    leader), as is a joint that is not revolute, continuous or prismatic, or a value outside
    its limits."""
    import pinocchio as pin

    joints = {e.getAttribute("name"): e for e in robot.childNodes
              if getattr(e, "tagName", None) == "joint"}  # a <transmission>'s <joint> is not one

    def child(element, tag):
        found = [c for c in element.childNodes if getattr(c, "tagName", None) == tag]
        return found[0] if found else None

    def numbers(element, attribute, default):
        text = element.getAttribute(attribute) if element is not None and element.hasAttribute(attribute) else None
        return np.array([float(x) for x in text.split()]) if text else np.array(default, dtype=float)

    values = {}
    for name, value in locked.items():
        joint = joints.get(name)
        if joint is None:
            raise InvalidValue(f"{where} names {name!r}, which is not a joint{nearest(name, joints)}")
        kind = joint.getAttribute("type")
        if kind not in ("revolute", "continuous", "prismatic"):
            raise InvalidValue(f"{where} names {name!r}, a {kind} joint: only revolute, continuous and prismatic "
                               "joints can be locked")
        if child(joint, "mimic") is not None:
            leader = child(joint, "mimic").getAttribute("joint")
            raise InvalidValue(f"{where} names {name!r}, a mimic joint: "
                               + (f"it is locked with {leader}, which [locked] names: remove its line"
                                  if leader in locked else f"lock the joint it follows ({leader})"))
        limit = child(joint, "limit")
        if kind != "continuous" and limit is not None:
            lower, upper = (float(limit.getAttribute(a) or 0.0) for a in ("lower", "upper"))
            if lower < upper and not lower <= value <= upper:
                raise InvalidValue(f"{where} puts {name} at {value:g}, outside its limits [{lower:g}, {upper:g}]")
        values[name] = value
    for name, joint in joints.items():  # the mimic joints that follow a locked one
        mimic = child(joint, "mimic")
        if mimic is not None and mimic.getAttribute("joint") in locked:
            multiplier = float(mimic.getAttribute("multiplier") or 1.0)
            offset = float(mimic.getAttribute("offset") or 0.0)
            values[name] = multiplier * locked[mimic.getAttribute("joint")] + offset
    for name, value in values.items():
        joint = joints[name]
        origin = child(joint, "origin")
        xyz, rpy = numbers(origin, "xyz", (0.0, 0.0, 0.0)), numbers(origin, "rpy", (0.0, 0.0, 0.0))
        axis = numbers(child(joint, "axis"), "xyz", (1.0, 0.0, 0.0))
        axis = axis / np.linalg.norm(axis)
        R = pin.rpy.rpyToMatrix(*rpy)
        if joint.getAttribute("type") == "prismatic":
            xyz = xyz + R @ (axis * value)
        else:
            R = R @ pin.AngleAxis(value, axis).matrix()
        for tag in _MOVING_JOINT_PARTS:
            while (part := child(joint, tag)) is not None:
                joint.removeChild(part)
        if origin is None:
            origin = joint.ownerDocument.createElement("origin")
            joint.appendChild(origin)
        origin.setAttribute("xyz", " ".join(repr(float(x)) for x in xyz))
        origin.setAttribute("rpy", " ".join(repr(float(x)) for x in pin.rpy.matrixToRpy(R)))
        joint.setAttribute("type", "fixed")


def _number_of(value) -> float:
    """A URDF attribute as a float (yourdfpy leaves some as strings); 0 where absent."""
    try:
        return float(value) if value is not None else 0.0
    except (TypeError, ValueError):
        raise InvalidValue(f"a URDF <dynamics> or <limit> value is not a number ({value!r})") from None


def check_tree(urdf_xml: str, where: str) -> None:
    """Refuse a URDF whose links and joints do not form one tree, naming the culprit.

    Every joint's parent and child must be declared links, no link may be the child of two
    joints, and exactly one link (the root) is no joint's child; with n links and n - 1 joints
    that leaves no room for a cycle. (yourdfpy and Pinocchio fail on such files with messages
    about their internals.)
    """
    try:
        root = ElementTree.fromstring(urdf_xml)
    except ElementTree.ParseError as exc:
        raise InvalidValue(f"{where}: malformed URDF XML: {exc}") from None
    links = [link.get("name") for link in root.findall("link")]
    if not links:
        raise InvalidValue(f"{where}: the URDF has no <link>")
    duplicated = sorted({n for n in links if links.count(n) > 1})
    if duplicated:
        raise InvalidValue(f"{where}: link {duplicated[0]!r} is declared twice")
    parent_of: dict[str, str] = {}
    joints = [joint.get("name") for joint in root.findall("joint")]
    duplicated = sorted({n for n in joints if joints.count(n) > 1})
    if duplicated:
        raise InvalidValue(f"{where}: joint {duplicated[0]!r} is declared twice")
    for joint in root.findall("joint"):
        name = joint.get("name")
        ends = {}
        for end in ("parent", "child"):
            element = joint.find(end)
            ends[end] = element.get("link") if element is not None else None
            if ends[end] is None:
                raise InvalidValue(f"{where}: joint {name!r} has no <{end} link=...>")
            if ends[end] not in links:
                raise InvalidValue(f"{where}: joint {name!r} names {end} link {ends[end]!r}, which is not declared")
        if ends["child"] in parent_of:
            raise InvalidValue(f"{where}: link {ends['child']!r} is the child of two joints ({parent_of[ends['child']]!r} "
                               f"and {name!r})")
        parent_of[ends["child"]] = name
    roots = [n for n in links if n not in parent_of]
    if len(roots) != 1:
        raise InvalidValue(f"{where}: the links form {'a cycle' if not roots else 'several trees'} (root links: "
                           f"{', '.join(roots) or 'none'}); a URDF is one tree")


#: An inertia matrix is positive semi-definite if its least eigenvalue is above -NOT_PSD times its
#: largest entry (or -NOT_PSD kg m^2 for entries below 1): rounding in a URDF's printed digits.
NOT_PSD = 1e-12


def check_inertial(link, where: str, moves: bool = True) -> None:
    """Refuse a link with a negative or non-finite mass or an inertia matrix that is not
    symmetric positive semi-definite (semi: the paper's point masses have no inertia about their
    centres). A link fixed to the root (``moves`` false) never enters M, C or g: its inertia
    that is not positive semi-definite is said (an ``OscarmWarning``) rather than refused, as a
    robot's URDF may carry one on a weightless part of its fixed base (TIAGo's antennas)."""
    inertial = getattr(link, "inertial", None)
    if inertial is None:
        return
    mass = float(inertial.mass if inertial.mass is not None else 0.0)
    if not np.isfinite(mass) or mass < 0:
        raise InvalidValue(f"{where}: link {link.name!r} has mass {mass:g}: a mass must be >= 0")
    inertia = np.asarray(inertial.inertia if inertial.inertia is not None else np.zeros((3, 3)), dtype=float)
    if not np.all(np.isfinite(inertia)):
        raise InvalidValue(f"{where}: link {link.name!r} has a non-finite inertia")
    smallest = float(np.linalg.eigvalsh(inertia).min())
    if smallest < -NOT_PSD * max(1.0, float(np.abs(inertia).max())):
        if not moves:
            warn(f"{where}: link {link.name!r} has an inertia matrix with eigenvalue {smallest:.3g}, which is not "
                 "physical; it is fixed to the root, so it does not enter the dynamics")
            return
        raise InvalidValue(f"{where}: link {link.name!r} has an inertia matrix with eigenvalue {smallest:.3g}: it must be "
                           'positive semi-definite (urdf_inertia = "repair" in [model] replaces it by the nearest one '
                           "that is, for a URDF you cannot edit)")


def links_fixed_to_root(robot) -> set[str]:
    """The root link of a yourdfpy URDF and the links joined to it by fixed joints alone: what
    never moves, whatever the coordinates."""
    children = {j.child for j in robot.robot.joints}
    fixed = [link.name for link in robot.robot.links if link.name not in children]
    for name in fixed:  # grows while it is walked
        fixed.extend(j.child for j in robot.robot.joints if j.parent == name and j.type == "fixed")
    return set(fixed)


def check_urdf(urdf_xml: str, params: ParameterSet):
    """Load the URDF with yourdfpy and check what oscarm relies on.

    Returns
    -------
    yourdfpy.URDF
        The loaded robot (with its scene graph, for forward kinematics).

    Raises
    ------
    OscarmError
        For unsupported joint types, a missing or non-prismatic base joint, a missing tip
        frame, or springs/dampers naming joints that do not exist.
    """
    import yourdfpy

    where = str(params.xacro)
    check_tree(urdf_xml, where)
    # yourdfpy logs through the root logger while it parses; the checks below report instead.
    logging.getLogger("yourdfpy").setLevel(logging.ERROR)
    try:
        with np.errstate(invalid="ignore", divide="ignore"):  # a zero axis is refused below, in one line
            robot = yourdfpy.URDF.load(
                io.StringIO(urdf_xml), build_scene_graph=True, load_meshes=False,
                build_collision_scene_graph=False,
            )
    except Exception as exc:
        raise InvalidValue(f"{where}: the URDF does not load: {exc}") from None
    joints = {j.name: j for j in robot.robot.joints}
    for joint in robot.robot.joints:
        if joint.type not in SUPPORTED_URDF_JOINTS:
            raise InvalidValue(
                f"{where}: joint {joint.name!r} has unsupported type {joint.type!r} "
                f"(oscarm models revolute, prismatic and fixed joints)"
            )
        if joint.type in ("revolute", "prismatic") and joint.limit is None:
            raise InvalidValue(f"{where}: joint {joint.name!r} has no <limit>")
        if joint.limit is not None and joint.type in ("revolute", "prismatic"):
            lower, upper = (_number_of(x) for x in (joint.limit.lower, joint.limit.upper))
            if not (np.isfinite(lower) and np.isfinite(upper)):
                raise InvalidValue(f"{where}: joint {joint.name!r} has non-finite limits")
            if lower > upper:
                raise InvalidValue(f"{where}: joint {joint.name!r} has limits lower = {lower:g} > upper = {upper:g}")
        if joint.type != "fixed":
            axis = np.asarray(joint.axis if joint.axis is not None else (1.0, 0.0, 0.0), dtype=float)
            if not np.all(np.isfinite(axis)) or np.linalg.norm(axis) < 1e-9:
                raise InvalidValue(f"{where}: joint {joint.name!r} has axis {axis.tolist()}: a joint axis needs a "
                                   "non-zero length (it is normalised)")
        friction = _number_of(getattr(joint.dynamics, "friction", None))
        if friction and params.urdf_friction == "refuse":
            raise InvalidValue(f"{where}: joint {joint.name!r} has URDF friction {friction:g}: oscarm models viscous "
                              'damping only (set urdf_friction = "ignore" in [model] to leave it out, or model it '
                              "as damping)")
    still = links_fixed_to_root(robot)
    for link in robot.robot.links:
        check_inertial(link, where, moves=link.name not in still)
    for name in params.base_joints:
        base = joints.get(name)
        if base is None:
            raise InvalidValue(f"{where}: no base joint {name!r}{nearest(name, joints)}")
        if base.type not in ("prismatic", "revolute"):
            raise InvalidValue(f"{where}: base joint {name!r} is {base.type}, not prismatic or revolute")
    links = [link.name for link in robot.robot.links]
    if params.tip_frame not in links:
        raise InvalidValue(f"{where}: no tip frame (link) {params.tip_frame!r}{nearest(params.tip_frame, links)}")
    check_base_on_chain(robot, params, where)
    for table, mapping in (("springs", params.springs), ("dampers", params.dampers)):
        for joint in mapping:
            if joint not in joints or joints[joint].type == "fixed":
                moving = [n for n, j in joints.items() if j.type != "fixed"]
                raise InvalidValue(f"{params.path}: [{table}] names {joint!r}, which is not a moving joint"
                                   f"{nearest(joint, moving)}")
    return robot


#: Below this (kg on a prismatic coordinate, kg m^2 on a revolute one) a coordinate moves no
#: inertia: a real joint's is many orders above it (a finger's 1e-9 kg m^2), a massless subtree's
#: is 0 to rounding.
NO_INERTIA = 1e-15


def check_moved_inertia(description) -> None:
    """Refuse a coordinate that moves no inertia (its links massless off its axis and without
    inertia about it): its entry of the joint-space inertia is 0 at every pose, its acceleration
    undefined, and every dynamics call would divide by zero. Checked on the model's coordinates
    (a mimic joint moves with the one it follows: S^T M S, :meth:`Structure.mimic_map`) with
    Pinocchio's CRBA at the neutral pose and at a seeded pose within the limits (a zero at one
    pose alone is that pose's singularity, not the model's)."""
    import pinocchio as pin

    model = description._model
    if model.nv == 0:
        return
    data = model.createData()
    S, c = description.structure.mimic_map()
    lower = np.where(np.isfinite(model.lowerPositionLimit), model.lowerPositionLimit, -np.pi)
    upper = np.where(np.isfinite(model.upperPositionLimit), model.upperPositionLimit, np.pi)
    diagonals = []
    for q in (pin.neutral(model), np.random.default_rng(0).uniform(lower, upper)):
        q = S @ (np.linalg.pinv(S) @ q) + c  # a pose the mimic joints keep
        M = pin.crba(model, data, q)
        diagonals.append(np.diag(S.T @ (0.5 * (M + M.T)) @ S))
    for i in np.flatnonzero((np.array(diagonals) <= NO_INERTIA).all(axis=0)):
        raise InvalidValue(f"{description.params.xacro}: joint {description.joint_names[i]!r} moves no inertia (the links "
                           "it carries have no mass off its axis and no inertia about it, so its acceleration is "
                           "undefined): give them a mass or an inertia, or make the joint fixed")


def check_base_on_chain(robot, params, where: str) -> None:
    """Refuse base joints that are not the first moving joints of the chain from the root to the tip.

    The base carries the arm: walking from the root towards the tip frame, the moving joints
    met first are the base's (in any order), then the arm's. A base joint off that chain, or
    one after an arm joint, is named.
    """
    parent_joint = {joint.child: joint for joint in robot.robot.joints}
    chain, link = [], params.tip_frame
    while link in parent_joint:
        joint = parent_joint[link]
        chain.append(joint)
        link = joint.parent
    moving = [j.name for j in reversed(chain) if j.type != "fixed"]
    for name in params.base_joints:
        if name not in moving:
            raise InvalidValue(f"{where}: base joint {name!r} is not on the chain from the root to the tip frame "
                               f"{params.tip_frame!r} ({', '.join(moving)})")
    first = moving[:len(params.base_joints)]
    late = [name for name in params.base_joints if name not in first]
    if late:
        arm = next(n for n in first if n not in params.base_joints)
        raise InvalidValue(f"{where}: base joint {late[0]!r} comes after {arm!r}, which is not a base joint, on the "
                           f"chain from the root: the base's joints are the chain's first moving joints "
                           f"({', '.join(moving)})")


@dataclass(frozen=True)
class ModelDescription:
    """A parameter set together with its expanded URDF and numeric Pinocchio model.

    Attributes
    ----------
    params : ParameterSet
    urdf_xml : str
        The expanded URDF text.
    xacro_includes : tuple of str
        Absolute paths of the files the xacro included (hashed with it for code reuse).
    """

    params: ParameterSet
    urdf_xml: str
    xacro_includes: tuple[str, ...] = ()

    @cached_property
    def robot(self):
        """The yourdfpy robot (checked by :func:`check_urdf`)."""
        return check_urdf(self.urdf_xml, self.params)

    @cached_property
    def continuous_joints(self) -> tuple[str, ...]:
        """The URDF's continuous joints (revolute without limits, one coordinate each)."""
        return tuple(j.name for j in self.robot.robot.joints if j.type == "continuous")

    @cached_property
    def placeholder_limits(self) -> tuple[str, ...]:
        """Joints whose URDF limits are lower = upper, a placeholder read as no limit."""
        return tuple(j.name for j in self.robot.robot.joints
                     if j.type in ("revolute", "prismatic") and j.limit is not None
                     and j.limit.lower is not None and j.limit.lower == j.limit.upper)

    @cached_property
    def joint_damping(self) -> dict[str, float]:
        """URDF ``<dynamics damping>`` by joint, N s/m or N m s/rad (the nonzero ones): added to D.

        A joint the parameter file's ``[dampers]`` names is left out: its parameter replaces the
        URDF's value (to lower or remove a URDF's damping one cannot edit, or to vary it)."""
        return {j.name: _number_of(j.dynamics.damping) for j in self.robot.robot.joints
                if j.dynamics is not None and _number_of(j.dynamics.damping) and j.name not in self.params.dampers}

    @cached_property
    def ignored_friction(self) -> dict[str, float]:
        """URDF ``<dynamics friction>`` by joint (the nonzero ones), left out of the model: only
        with ``urdf_friction = "ignore"`` (else such a joint is an error)."""
        return {j.name: _number_of(j.dynamics.friction) for j in self.robot.robot.joints
                if j.dynamics is not None and _number_of(j.dynamics.friction)}

    @cached_property
    def pinocchio_xml(self) -> str:
        """The URDF as Pinocchio reads it: continuous joints as revolute with huge limits."""
        if not self.continuous_joints:
            return self.urdf_xml
        root = ElementTree.fromstring(self.urdf_xml)
        for joint in root.iter("joint"):
            if joint.get("type") == "continuous":
                joint.set("type", "revolute")
                limit = joint.find("limit")
                if limit is None:
                    limit = ElementTree.SubElement(joint, "limit", effort="0", velocity="0")
                limit.set("lower", repr(-_UNBOUNDED))
                limit.set("upper", repr(_UNBOUNDED))
        return ElementTree.tostring(root, encoding="unicode")

    def pinocchio_model(self, mimic: bool = True):
        """A fresh numeric ``pinocchio.Model`` with this parameter set's gravity.

        Mimic joints are Pinocchio's mimic joints (no coordinate of their own) unless
        ``mimic=False``. Continuous joints and joints with placeholder limits (lower = upper)
        have no position limits (plus and minus infinity).
        """
        import pinocchio as pin

        try:
            model = pin.buildModelFromXML(self.pinocchio_xml, mimic=mimic)
        except Exception as exc:
            raise InvalidValue(f"{self.params.xacro}: Pinocchio cannot build the model: {exc}") from None
        g = self.params.parameters[self.params.gravity_parameter].value
        model.gravity.linear = g * np.asarray(self.params.gravity_direction)
        lower, upper = model.lowerPositionLimit.copy(), model.upperPositionLimit.copy()
        for name in (*self.continuous_joints, *self.placeholder_limits):
            if model.existJointName(name) and model.joints[model.getJointId(name)].nq == 1:
                i = model.joints[model.getJointId(name)].idx_q
                lower[i], upper[i] = -np.inf, np.inf
        model.lowerPositionLimit, model.upperPositionLimit = lower, upper
        for j in range(1, model.njoints):
            model.jointPlacements[j] = _without_residue(pin, model.jointPlacements[j])
        for f in range(model.nframes):
            frame = model.frames[f]
            frame.placement = _without_residue(pin, frame.placement)
            model.frames[f] = frame
        return model

    def chain_points(self, Q) -> tuple[np.ndarray, tuple[tuple[int, int], ...]]:
        """Where the arm is, for drawing it: the world positions of the root, of every joint's
        origin and of the tip frame at each pose, and the segments joining them (each joint to
        its parent, the tip to its joint), so a tree (a hand's fingers) draws as one.

        Parameters
        ----------
        Q : array_like, shape (k, nq)
            Poses, model order (:attr:`joint_names`; m, rad).

        Returns
        -------
        points : ndarray, shape (k, njoints + 1, 3)
            m, world frame: index 0 the root (Pinocchio's universe), then the joints in
            Pinocchio's order, the tip last.
        edges : tuple of (int, int)
            Pairs of indices into the points' second axis.
        """
        import pinocchio as pin

        model = self.pinocchio_model()
        Q = np.atleast_2d(np.asarray(Q, dtype=float))
        if Q.shape[1] != model.nq:
            raise InvalidValue(f"chain_points needs poses of {model.nq} coordinates ({', '.join(self.joint_names)}); "
                               f"got {Q.shape[1]}")
        data = model.createData()
        tip = frame_index(model, self.params.tip_frame)
        frame = model.frames[tip]
        tip_joint = int(frame.parentJoint)
        points = np.empty((len(Q), model.njoints + 1, 3))
        for k, q in enumerate(Q):
            pin.forwardKinematics(model, data, q)
            pin.updateFramePlacement(model, data, tip)
            points[k, :-1] = [data.oMi[j].translation for j in range(model.njoints)]
            points[k, -1] = data.oMf[tip].translation
        edges = tuple((int(model.parents[j]), j) for j in range(1, model.njoints)) + ((tip_joint, model.njoints),)
        return points, edges

    def base_axes(self) -> np.ndarray:
        """Each base joint's axis in the world frame at the neutral pose, shape (nb, 3): the
        direction it slides along (prismatic) or turns about (revolute), a unit vector."""
        import pinocchio as pin

        model = self.pinocchio_model()
        data = model.createData()
        pin.computeJointJacobians(model, data, pin.neutral(model))
        axes = []
        for name in self.params.base_joints:
            joint = model.getJointId(name)
            column = pin.getJointJacobian(model, data, joint, pin.LOCAL_WORLD_ALIGNED)[:, model.joints[joint].idx_v]
            axis = column[3:] if np.linalg.norm(column[3:]) > 0.5 else column[:3]
            axes.append(axis / np.linalg.norm(axis))
        return np.array(axes)

    @cached_property
    def _model(self):
        """Every joint with its own type (mimic joints too): the bridge's view."""
        return self.pinocchio_model(mimic=False)

    @cached_property
    def structure(self) -> Structure:
        """The joint tree in Pinocchio's order, checked against what the bridge supports."""
        model = self._model
        types, axes = [], []
        for j in range(1, model.njoints):
            short = model.joints[j].shortname()
            if short not in BRIDGE_JOINTS:
                raise InvalidValue(
                    f"{self.params.xacro}: joint {model.names[j]!r} becomes Pinocchio's {short}, "
                    "which oscarm does not support"
                )
            types.append(BRIDGE_JOINTS[short])
            axis = getattr(model.joints[j].extract(), "axis", None)
            axes.append(tuple(float(a) for a in axis) if "Unaligned" in short else ())
        try:
            tip = model.frames[frame_index(model, self.params.tip_frame)]
        except OscarmError as exc:
            raise InvalidValue(f"{self.params.xacro}: tip frame: {exc}") from None
        names = tuple(model.names[j] for j in range(1, model.njoints))
        mimic = []
        for joint in self.robot.robot.joints:
            if joint.mimic is None or joint.type == "fixed":
                continue
            if joint.mimic.joint not in names:
                raise InvalidValue(f"{self.params.xacro}: joint {joint.name!r} mimics {joint.mimic.joint!r}, "
                                  "which is not a moving joint")
            follower, leader = names.index(joint.name), names.index(joint.mimic.joint)
            if leader >= follower:
                raise InvalidValue(f"{self.params.xacro}: joint {joint.name!r} mimics {joint.mimic.joint!r}, which comes "
                                  "after it in the tree (Pinocchio builds a mimic joint after the joint it follows)")
            mimic.append((follower, leader, float(joint.mimic.multiplier if joint.mimic.multiplier is not None else 1.0),
                          float(joint.mimic.offset or 0.0)))
        followers = {m[0] for m in mimic}
        for index, leader, _, _ in mimic:
            if leader in followers:
                raise InvalidValue(f"{self.params.xacro}: joint {names[index]!r} mimics {names[leader]!r}, itself a mimic "
                                  "joint: chains of mimic joints are not supported")
            for table, mapping in (("springs", self.params.springs), ("dampers", self.params.dampers)):
                if names[index] in mapping:
                    raise InvalidValue(f"{self.params.path}: [{table}] names the mimic joint {names[index]!r}, which has "
                                      "no coordinate of its own")
        return Structure(
            joint_types=tuple(types),
            joint_axes=tuple(axes),
            parents=tuple(int(model.parents[j]) for j in range(1, model.njoints)),
            joint_names=names,
            tip_parent_joint=int(tip.parentJoint),
            tip_frame=self.params.tip_frame,
            mimic=tuple(mimic),
        )

    @property
    def joint_names(self) -> tuple[str, ...]:
        """The coordinates' joint names in model (Pinocchio) order: the order of q, v and every
        output (a mimic joint has no coordinate: it follows the joint it mimics)."""
        return self.structure.coordinates

    @property
    def nq(self) -> int:
        """Number of configuration coordinates (equal to nv for these joints)."""
        return len(self.structure.coordinates)

    @property
    def task_rows(self) -> tuple[int, ...]:
        """Rows of the 6-D frame velocity that form the task coordinates H."""
        return tuple(AXES.index(a) for a in self.params.task_axes)

    def fields(self) -> np.ndarray:
        """Every numeric field of the model, in the layout ``fields(p)`` has for the bridge.

        Per joint: the joint placement (rotation column-major, then translation; 12), the
        body inertia (mass, lever 3, rotational inertia at the CoM xx, xy, yy, xz, yz, zz; 10);
        then the tip frame placement (12) and gravity (3). Shape (22 * njoints + 15,).
        """
        model = self._model
        out = []
        for j in range(1, model.njoints):
            placement = model.jointPlacements[j]
            out += list(placement.rotation.flatten(order="F")) + list(placement.translation)
            inertia = model.inertias[j]
            I = inertia.inertia
            out += [inertia.mass, *inertia.lever, I[0, 0], I[0, 1], I[1, 1], I[0, 2], I[1, 2], I[2, 2]]
        tip = model.frames[frame_index(model, self.params.tip_frame)].placement
        out += list(tip.rotation.flatten(order="F")) + list(tip.translation)
        out += list(model.gravity.linear)
        return np.array(out, dtype=float)


def _without_residue(pin, placement):
    """``placement`` with its rotation's entries within :data:`ROTATION_RESIDUE` of 0 set to 0."""
    R = placement.rotation.copy()
    R[np.abs(R) <= ROTATION_RESIDUE] = 0.0
    return pin.SE3(R, placement.translation.copy())


def describe(params: ParameterSet) -> ModelDescription:
    """Expand, load and check the model of a parameter set."""
    includes: list[str] = []
    urdf_xml = expand_xacro(params, includes)
    description = ModelDescription(params, urdf_xml, tuple(dict.fromkeys(includes)))
    description.robot  # noqa: B018 - runs the structural checks now, not at first use
    description.structure  # noqa: B018
    for joint in description.placeholder_limits:
        warn(f"{params.xacro}: joint {joint!r} has limits lower = upper, read as no limit")
    if description.ignored_friction:
        joints = ", ".join(description.ignored_friction)
        warn(f'{params.xacro}: URDF friction left out of the model (urdf_friction = "ignore") on {joints}')
    check_task_axes(description)
    check_moved_inertia(description)
    for joint in params.initial:
        if joint not in description.joint_names:
            raise InvalidValue(f"{params.path}: [initial] names {joint!r}, which is not a joint"
                               f"{nearest(joint, description.joint_names)} ({', '.join(description.joint_names)})")
        if joint in params.base_joints:
            raise InvalidValue(f"{params.path}: [initial] names the base joint {joint!r}, which always starts at "
                              "static equilibrium (use initial_base_offset)")
    return description


def check_task_axes(description: ModelDescription, samples: int = 8, seed: int = 0) -> None:
    """Refuse task axes the tip cannot move along: J (rows of ``task_axes``) of full rank m at no
    pose of ``samples`` random ones within the joint limits (a planar arm cannot track z).

    Such a task is not an error the closed loop would show: J+ would drop the row and the run
    would end "not diverged" with that axis never tracked.
    """
    import pinocchio as pin

    model = description.pinocchio_model()
    data = model.createData()
    frame = frame_index(model, description.params.tip_frame)
    lower = np.where(np.isfinite(model.lowerPositionLimit), model.lowerPositionLimit, -np.pi)
    upper = np.where(np.isfinite(model.upperPositionLimit), model.upperPositionLimit, np.pi)
    rows = list(description.task_rows)
    rng = np.random.default_rng(seed)
    best = np.zeros(len(rows))
    for _ in range(samples):
        q = rng.uniform(lower, upper)
        J = pin.computeFrameJacobian(model, data, q, frame, pin.LOCAL_WORLD_ALIGNED)[rows]
        if np.linalg.matrix_rank(J, tol=1e-9) == len(rows):
            return
        best = np.maximum(best, np.abs(J).max(axis=1))
    axes = description.params.task_axes
    dead = [a for a, b in zip(axes, best) if b < 1e-9]
    why = (f"the tip cannot move along {', '.join(dead)}" if dead else
           f"the tip's motion along {', '.join(axes)} is not independent")
    raise InvalidValue(f"{description.params.path}: task_axes {list(axes)}: {why} at any of {samples} random poses "
                       "(J has rank < m); choose axes the arm can move along")


def load_description(
    params: str | Path | ParameterSet | ModelDescription | None = None, overrides: Mapping[str, object] | None = None
) -> ModelDescription:
    """Read a parameter file (or take a parameter set), apply overrides, expand and check.

    Parameters
    ----------
    params : str, Path, ParameterSet or ModelDescription, optional
        Parameter file or an already loaded set; defaults to the built-in model. A description
        already read is returned as it is (without overrides: nothing to expand again).
    overrides : mapping of str to float or str, optional
        Parameter values replacing the file's.

    Returns
    -------
    ModelDescription
    """
    if isinstance(params, ModelDescription) and not overrides:
        return params
    if isinstance(params, ModelDescription):
        params = params.params
    if isinstance(params, ParameterSet):
        pset = params.with_values(overrides) if overrides else params
    else:
        pset = load_parameters(params, overrides)
    return describe(pset)

