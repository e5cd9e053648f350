"""The bridge is generic: a spatial arm with unaligned joints, rod inertias and task axes x, z."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import assert_close, random_states
from test_consistency import TOL_PINOCCHIO, pinocchio_terms

import oscarm
from oscarm import InvalidValue, OscarmError
from oscarm.symbolic import derive
from oscarm.urdf import load_description

FIXTURE = Path(__file__).parent / "fixtures" / "skewed_arm.toml"


class SkewedCase:
    name = "skewed"

    def __init__(self):
        self.description = load_description(FIXTURE)
        self.compiled = oscarm.compile_model(FIXTURE)
        self.pin_model = self.description.pinocchio_model()
        self.nq = self.description.nq
        self.base = self.description.joint_names.index("slide")
        self.q, self.v, self.a = random_states(self.nq, self.base)


@pytest.fixture(scope="module")
def skewed():
    return SkewedCase()


def test_joint_types_are_the_unaligned_ones(skewed):
    s = skewed.description.structure
    assert s.joint_names == ("slide", "shoulder", "elbow", "extend")
    assert s.joint_types == ("PrismaticUnaligned", "RevoluteUnaligned", "RX", "PZ")


def test_compiled_matches_pinocchio_on_a_spatial_arm(skewed):
    c = skewed.compiled
    refs = [pinocchio_terms(skewed, q, v, a) for q, v, a in zip(skewed.q, skewed.v, skewed.a)]
    compiled = {
        "M": c.M(skewed.q), "nle": c.nle(skewed.q, skewed.v), "g": c.g(skewed.q),
        "C": c.C(skewed.q, skewed.v), "rnea": c.rnea(skewed.q, skewed.v, skewed.a),
        "aba": c.aba(skewed.q, skewed.v, skewed.a), "J": c.J(skewed.q),
        "Jdot": c.Jdot(skewed.q, skewed.v), "tip_placement": c.tip_placement(skewed.q),
        "tip": c.tip(skewed.q),
    }
    for name, values in compiled.items():
        assert_close(values, np.array([r[name] for r in refs]), TOL_PINOCCHIO, f"skewed {name}")
    assert c.J(skewed.q).shape == (len(skewed.q), 2, 4)


def test_springs_keyed_by_joint_name(skewed):
    K = skewed.compiled.K()
    assert K[0, 0] == 500.0 and K[1, 1] == 3.0 and np.count_nonzero(K) == 2


def test_parametric_variant_refuses_non_affine_fields(skewed):
    with pytest.raises(OscarmError, match="not affine in the parameters; the parametric variant needs point masses"):
        derive(skewed.description, parametric=True)


def test_a_mass_parameter_merged_with_another_centre_of_mass_is_refused_with_the_fix(tmp_path):
    """A 0.5 kg plate fixed under the base carriage (mass Mb) 0.1 m off its centre: Pinocchio merges
    the two into one body whose centre of mass 0.05 / (Mb + 0.5) is not affine in Mb; the refusal
    says which link to move, and with the plate at the carriage's centre it builds parametric."""
    from test_bad_input import XACRO, write_model

    from oscarm.urdf import load_description

    def plate(at):
        return XACRO.read_text().replace('<joint name="theta1" type="revolute">', (
            '<link name="plate"><inertial><mass value="0.5"/><origin xyz="0 0 0"/><inertia ixx="0" ixy="0" ixz="0" '
            'iyy="0" iyz="0" izz="0"/></inertial></link>\n  <joint name="plate_joint" type="fixed"><parent link="base"/>'
            f'<child link="plate"/><origin xyz="{at} 0 0"/></joint>\n  <joint name="theta1" type="revolute">'), 1)

    (tmp_path / "off").mkdir()
    (tmp_path / "on").mkdir()
    with pytest.raises(InvalidValue, match=r"x_b\.body\.lever\.x.* are not affine in the parameters; a mass parameter "
                                           r"on a link that a fixed joint merges with another link"):
        derive(load_description(write_model(tmp_path / "off", plate(0.1))), parametric=True)
    assert derive(load_description(write_model(tmp_path / "on", plate(0.0))), parametric=True) is not None
    # A kernel baked for it keeps the cause, for the verbs that need a parametric one to name.
    from oscarm.generation import baked_reason

    because = baked_reason(load_description(tmp_path / "off" / "params.toml"))
    import re

    centre = re.search(r"give that link the other's centre of mass, \((\S+), (\S+), (\S+)\) m in the frame of joint "
                       r"'x_b''s child link \(its mass 0.5 kg\)\Z", because)
    np.testing.assert_allclose([float(x) for x in centre.groups()], [0.1, 0.0, 0.0], atol=1e-12)
    # And so it is: the carriage's point mass at the plate's centre builds parametric.
    (tmp_path / "moved").mkdir()
    moved = plate(0.1).replace('<xacro:point_mass mass="$(arg Mb)" x="0"/>', '<xacro:point_mass mass="$(arg Mb)" x="0.1"/>')
    assert moved != plate(0.1)
    assert derive(load_description(write_model(tmp_path / "moved", moved)), parametric=True) is not None
