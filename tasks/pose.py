"""Scanner poses: unit quaternions to rotation matrices and back, and the registration matrix.

E57 gives a scan's pose as a rotation quaternion ``(w, x, y, z)`` and a translation, world =
R . local + t (column vectors); PTX gives a 4 x 4 matrix M with world = [x y z 1] . M (row
vectors). :func:`registration_matrix` turns the one into the other, so both formats' points go
through the same float64 product (``M[:3, :3] = R.T``, ``M[3, :3] = t``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["matrix_quaternion", "quaternion_matrix", "registration_matrix"]


def quaternion_matrix(q: Sequence[float]) -> np.ndarray:
    """The rotation matrix R (3, 3) float64 of the quaternion ``(w, x, y, z)`` (normalised
    first; E57 requires a unit quaternion, writers round it).

    Raises
    ------
    ValueError
        A quaternion that is not finite or is zero.
    """
    w, x, y, z = (float(v) for v in q)
    n = np.sqrt(w * w + x * x + y * y + z * z)
    if not np.isfinite(n) or n == 0.0:
        raise ValueError(f"the rotation quaternion {tuple(q)} is not a rotation")
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def matrix_quaternion(rotation: np.ndarray) -> np.ndarray:
    """The unit quaternion ``(w, x, y, z)`` (w >= 0) of a rotation matrix R (3, 3), by
    Shepperd's method (stable for every angle).

    Raises
    ------
    ValueError
        A matrix that is not a rotation (not orthonormal within 1e-6, or a reflection).
    """
    r = np.asarray(rotation, dtype=np.float64)
    if r.shape != (3, 3) or not np.allclose(r @ r.T, np.eye(3), atol=1e-6) \
            or np.linalg.det(r) < 0:
        raise ValueError("the scanner axes are not a rotation (orthonormal, right-handed)")
    tr = np.trace(r)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
    out = np.array(q)
    out /= np.linalg.norm(out)
    return -out if out[0] < 0 else out


def registration_matrix(q: Sequence[float], t: Sequence[float]) -> np.ndarray:
    """The PTX-style registration matrix M (4, 4) float64 of the pose (quaternion ``q`` =
    ``(w, x, y, z)``, translation ``t`` in metres): world = [x y z 1] . M."""
    m = np.eye(4)
    m[:3, :3] = quaternion_matrix(q).T
    m[3, :3] = np.asarray(t, dtype=np.float64)
    return m
