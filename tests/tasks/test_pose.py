"""Quaternions and registration matrices, against scipy's rotations."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from furnace_wall.tasks.pose import matrix_quaternion, quaternion_matrix, registration_matrix


@pytest.mark.parametrize("seed", range(5))
def test_quaternion_matrix_is_scipys_rotation(seed):
    r = Rotation.random(random_state=seed)
    x, y, z, w = r.as_quat()  # scipy's order is scalar last
    np.testing.assert_allclose(quaternion_matrix((w, x, y, z)), r.as_matrix(), atol=1e-15)


@pytest.mark.parametrize("angle_deg", [0.0, 90.0, 179.9, 180.0])
def test_matrix_quaternion_round_trips_every_angle(angle_deg):
    for axis in np.eye(3):
        m = Rotation.from_rotvec(np.radians(angle_deg) * axis).as_matrix()
        q = matrix_quaternion(m)
        assert q[0] >= 0 and np.isclose(np.linalg.norm(q), 1.0)
        np.testing.assert_allclose(quaternion_matrix(q), m, atol=1e-15)


def test_registration_matrix_maps_local_points_as_the_pose_does():
    r = Rotation.random(random_state=7)
    x, y, z, w = r.as_quat()
    t = np.array([500013.25, 200003.5, 100.675])
    m = registration_matrix((w, x, y, z), t)
    pts = np.random.default_rng(1).normal(size=(10, 3)) * 10
    world_rows = np.hstack([pts, np.ones((10, 1))]) @ m  # PTX: [x y z 1] . M
    np.testing.assert_allclose(world_rows[:, :3], r.apply(pts) + t, rtol=0, atol=1e-9)


def test_not_a_rotation_is_refused():
    with pytest.raises(ValueError, match="not a rotation"):
        quaternion_matrix((0, 0, 0, 0))
    with pytest.raises(ValueError, match="not a rotation"):
        matrix_quaternion(np.diag([1.0, 1.0, -1.0]))
