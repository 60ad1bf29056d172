"""The map frame's angle and transform against numpy's libm on known geometry."""

from __future__ import annotations

import numpy as np

from furnace_wall.tasks.frame import AxisFrame, polar_in_place

TWO_PI = 2.0 * np.pi


def _libm_turn(b: np.ndarray, a: np.ndarray) -> np.ndarray:
    t = np.arctan2(b, a)
    t = np.where(t < 0.0, t + TWO_PI, t)
    return np.where(t >= TWO_PI, t - TWO_PI, t)


def _turn_error(got: np.ndarray, want: np.ndarray) -> np.ndarray:
    e = np.abs(got - want)
    return np.minimum(e, TWO_PI - e)  # 2 pi - tiny and 0 are the same direction


def test_polar_angle_is_libm_atan2_within_one_ulp_of_two_pi():
    rng = np.random.default_rng(3)
    a = np.concatenate([rng.normal(0, 5, 200_000), rng.normal(0, 1e-6, 1000)])
    b = np.concatenate([rng.normal(0, 5, 200_000), rng.normal(0, 1e3, 1000)])
    # every octant boundary (where the reduction switches) and just either side of it
    t = np.array([k * np.pi / 8 + e for k in range(17) for e in (-1e-9, 0.0, 1e-9)])
    a = np.concatenate([a, 3.0 * np.cos(t), [1.0, 0.0, -1.0, 0.0, 1.0, 1.0, -2.5]])
    b = np.concatenate([b, 3.0 * np.sin(t), [0.0, 1.0, 0.0, -1.0, -1e-300, 1e-300, -1e-300]])
    theta, r = a.copy(), b.copy()
    polar_in_place(theta, r, a.size)
    assert np.all((theta >= 0.0) & (theta < TWO_PI))
    assert _turn_error(theta, _libm_turn(b, a)).max() <= np.spacing(TWO_PI)
    np.testing.assert_allclose(r, np.hypot(a, b), rtol=4e-16, atol=0)
    # the axes exactly
    np.testing.assert_array_equal(theta[-7:-3], [0.0, np.pi / 2, np.pi, 1.5 * np.pi])


def test_polar_on_the_axis_is_zero_and_non_finite_is_nan():
    a = np.array([0.0, -0.0, 0.0, np.nan, 1.0, np.inf, 2.0, 7.0])
    b = np.array([0.0, 0.0, -0.0, 1.0, np.nan, 1.0, -np.inf, 3.0])
    theta, r = a.copy(), b.copy()
    polar_in_place(theta, r, 7)  # only the first n: the last pair stays as it was
    np.testing.assert_array_equal(theta[:3], 0.0)
    np.testing.assert_array_equal(r[:3], 0.0)
    assert np.isnan(theta[3:7]).all()
    assert (theta[7], r[7]) == (7.0, 3.0)


def test_to_cylindrical_round_trips_known_points_on_a_tilted_axis():
    frame = AxisFrame.from_arrays(np.array([500_123.4, 6_200_456.7, 12.3]),
                                  np.array([0.01, -0.02, 1.0]))
    rng = np.random.default_rng(5)
    theta = rng.uniform(0, TWO_PI, 5000)
    z = rng.uniform(0, 30, 5000)
    r = rng.uniform(3, 8, 5000)
    world = frame.to_world(theta, z, r)
    got = frame.to_cylindrical(world)
    # world coordinates ~6.2e6 m are kept to ~1e-9 m (their float64 spacing): a few of those
    ulp = np.spacing(6.2e6)
    assert _turn_error(got[0], theta).max() < 4 * ulp / 3.0  # at r >= 3 m
    np.testing.assert_allclose(got[1], z, rtol=0, atol=4 * ulp)
    np.testing.assert_allclose(got[2], r, rtol=0, atol=4 * ulp)
    nan = frame.to_cylindrical(np.full((2, 3), np.nan))
    assert all(np.isnan(x).all() for x in nan)
