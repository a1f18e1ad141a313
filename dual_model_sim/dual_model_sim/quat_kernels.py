"""The rotation matrix of a quaternion, shared by the solver's and the contact's kernels.

Its own module so that :mod:`dual_model_sim.kernels` and :mod:`dual_model_sim.contact_kernels`
(which ``kernels._integrate`` calls) both use it without importing each other.
"""

from __future__ import annotations

from numba import njit


@njit(cache=True, inline="always")
def quat_matrix(qx: float, qy: float, qz: float, qw: float):
    """Rotation matrix of a unit quaternion as 9 scalars (row major).

    Exact identity for (0, 0, 0, 1), so the rest pose stays a bitwise fixed point.
    """
    return (1.0 - 2.0 * (qy * qy + qz * qz), 2.0 * (qx * qy - qz * qw), 2.0 * (qx * qz + qy * qw),
            2.0 * (qx * qy + qz * qw), 1.0 - 2.0 * (qx * qx + qz * qz), 2.0 * (qy * qz - qx * qw),
            2.0 * (qx * qz - qy * qw), 2.0 * (qy * qz + qx * qw), 1.0 - 2.0 * (qx * qx + qy * qy))
