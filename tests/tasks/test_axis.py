"""Tests of furnace_wall.tasks.axis: the robust centre line through the circle centres."""

from __future__ import annotations

import numpy as np
import pytest

from furnace_wall.tasks import axis
from furnace_wall.tasks.axis import fit_axis
from furnace_wall.tasks.frame import AxisFrame


def centres(seed: int, *, m: int = 460, outliers: float = 0.2, noise_m: float = 0.001,
            direction=(0.012, -0.02, 1.0), point=(512.3, -301.7, 95.0)):
    """Circle centres on a tilted line every 5 cm of height, some of them thrown off by up to
    1.5 m (circles fitted to inner structures); returns (centres, true point, unit direction,
    outlier mask)."""
    rng = np.random.default_rng(seed)
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    p = np.asarray(point, float)
    z = p[2] + np.arange(m) * 0.05
    on = p + ((z - p[2]) / d[2])[:, None] * d
    on[:, :2] += rng.normal(0, noise_m, (m, 2))
    bad = rng.random(m) < outliers
    throw = rng.uniform(0.1, 1.5, bad.sum()) * np.exp(1j * rng.uniform(0, 2 * np.pi, bad.sum()))
    on[bad, 0] += throw.real
    on[bad, 1] += throw.imag
    return on, p, d, bad


def distance_to_line(q: np.ndarray, p: np.ndarray, d: np.ndarray) -> float:
    v = q - p
    return float(np.linalg.norm(v - (v @ d) * d))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_tilted_line_with_outliers(seed: int) -> None:
    c, p, d, bad = centres(seed)
    point, direction, inliers = fit_axis(c)
    assert direction[2] > 0
    assert np.linalg.norm(direction) == pytest.approx(1.0, abs=1e-12)
    assert np.arccos(min(1.0, float(direction @ d))) < 1e-4
    assert distance_to_line(point, p, d) < 0.001
    # the returned point is at the lowest inlier centre's height
    assert point[2] == pytest.approx(c[inliers, 2].min(), abs=1e-9)
    # every good centre is an inlier; no centre thrown off by more than the band is
    off = np.array([distance_to_line(q, p, d) for q in c])
    assert np.all(inliers[~bad])
    assert not np.any(inliers & (off > 0.05 + 0.003))
    # a point on the true line at the far end also lies on the fitted one
    far = p + (c[-1, 2] - p[2]) / d[2] * d
    assert distance_to_line(far, point, direction) < 0.001
    AxisFrame.from_arrays(point, direction)  # the map frame accepts it


def test_direction_points_up_whatever_the_order() -> None:
    c, p, d, _ = centres(3)
    a = fit_axis(c)
    b = fit_axis(c[::-1].copy())
    assert b[1][2] > 0
    np.testing.assert_allclose(a[1], b[1], atol=1e-9)
    np.testing.assert_allclose(a[0], b[0], atol=1e-6)
    np.testing.assert_array_equal(a[2], b[2][::-1])


def test_deterministic_given_seed() -> None:
    c, *_ = centres(4, outliers=0.4)
    a = fit_axis(c, seed=7)
    b = fit_axis(c, seed=7)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)


def test_weights_decide_between_two_lines() -> None:
    """Two candidate lines: the one carried by the heavier centres wins."""
    c1, p1, d1, _ = centres(5, m=200, outliers=0.0)
    c2, p2, d2, _ = centres(6, m=260, outliers=0.0, point=(513.3, -301.7, 95.025))
    c = np.r_[c1, c2]
    w = np.r_[np.full(200, 10.0), np.ones(260)]
    _, direction, inliers = fit_axis(c, weights=w)
    assert inliers[:200].all()
    assert not inliers[200:].any()
    _, _, inliers = fit_axis(c)
    assert inliers[200:].all()
    assert not inliers[:200].any()


def test_nan_rows_are_ignored() -> None:
    c, p, d, _ = centres(7, outliers=0.0)
    c[::10] = np.nan
    point, direction, inliers = fit_axis(c)
    assert not inliers[::10].any()
    assert np.arccos(min(1.0, float(direction @ d))) < 1e-4
    assert distance_to_line(point, p, d) < 0.001


def test_too_few_centres() -> None:
    with pytest.raises(ValueError, match="at least 3 circle centres"):
        fit_axis(np.array([[0, 0, 0], [0, 0, 1.0]]))
    with pytest.raises(ValueError, match="at least 3 circle centres"):
        fit_axis(np.array([[0, 0, 0], [0, 0, 1.0], [np.nan, 0, 2]]))
    with pytest.raises(ValueError, match="near-vertical"):
        fit_axis(np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0.0]]))
    with pytest.raises(ValueError, match="shape"):
        fit_axis(np.zeros((4, 2)))


def test_line_distances_match_naive() -> None:
    rng = np.random.default_rng(8)
    q = rng.normal(size=(13, 3))
    p = rng.normal(size=(5, 3))
    d = rng.normal(size=(5, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    got = axis._line_distances(q, p, d)
    for h in range(5):
        for k in range(13):
            v = q[k] - p[h]
            want = np.linalg.norm(np.cross(v, d[h]))
            assert got[h, k] == pytest.approx(want, abs=1e-12)
