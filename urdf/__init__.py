"""Stage 1 of the data path: parameter files and the parameterised xacro/URDF.

``urdf/params/*.toml`` hold the numbers; ``urdf/*.urdf.xacro`` the geometry. xacro expands them
into a URDF, yourdfpy checks its structure, Pinocchio builds the numeric model.
"""

from oscarm.urdf.description import (
    ModelDescription,
    Structure,
    check_urdf,
    describe,
    expand_xacro,
    frame_index,
    load_description,
)
from oscarm.urdf.params import DEFAULT_PARAMS, Parameter, ParameterSet, load_parameters

__all__ = [
    "DEFAULT_PARAMS",
    "ModelDescription",
    "Parameter",
    "ParameterSet",
    "Structure",
    "check_urdf",
    "describe",
    "expand_xacro",
    "frame_index",
    "load_description",
    "load_parameters",
]
