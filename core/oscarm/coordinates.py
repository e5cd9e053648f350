"""Coordinate order: the model's (URDF/Pinocchio joint order) and the paper's (a neutral module).

The model orders coordinates as its joints appear in the URDF tree, [x_b, theta1, theta2] for
the default model. The paper writes x = [q, x_b] = [theta1, theta2, x_b] (Eq. 3). Every output
of oscarm is in model order and names its coordinates; this is the one mapping between the two.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from oscarm.errors import InvalidValue

#: The paper's coordinates x = [theta1, theta2, x_b] (Eq. 3), by the default model's joint names.
PAPER_ORDER = ("theta1", "theta2", "x_b")


def paper_permutation(joint_names: Sequence[str], paper_order: Sequence[str] = PAPER_ORDER) -> np.ndarray:
    """Indices ``perm`` such that ``x_model[perm]`` is in the paper's order.

    Parameters
    ----------
    joint_names : sequence of str
        Coordinate names in model order.
    paper_order : sequence of str, optional
        The paper's order of the same names.

    Returns
    -------
    ndarray of int, shape (nq,)
        Apply to vectors as ``x[..., perm]`` and to matrices as ``A[..., perm][..., perm, :]``.
    """
    if sorted(joint_names) != sorted(paper_order):
        raise InvalidValue(f"coordinates {list(joint_names)} are not the paper's {list(paper_order)}")
    return np.array([list(joint_names).index(n) for n in paper_order])


#: Task axes a parameter file may name: the tip's position along the world axes, m, and its
#: orientation about them, rad (the rows of the frame Jacobian in LOCAL_WORLD_ALIGNED, in
#: Pinocchio's order: linear, then angular).
TASK_AXES = ("x", "y", "z", "rx", "ry", "rz")
#: The rotational ones: their task coordinate is the rotation vector of the tip's orientation
#: relative to its orientation at the start, log(R R_0^T), rad (see the README, "Orientation").
ROTATION_AXES = ("rx", "ry", "rz")


def split_task_axes(task_axes: Sequence[str]) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """Indices into ``task_axes`` of its position axes and of its rotational axes, each in order."""
    position = tuple(i for i, a in enumerate(task_axes) if a not in ROTATION_AXES)
    rotation = tuple(i for i, a in enumerate(task_axes) if a in ROTATION_AXES)
    return position, rotation


def axis_unit(axis: str) -> str:
    """The unit of a task axis' coordinate: ``"rad"`` for a rotational axis, else ``"m"``."""
    return "rad" if axis in ROTATION_AXES else "m"
