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
