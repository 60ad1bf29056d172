"""The map fill against a naive reference; band-wise filling equals whole-map filling."""

from __future__ import annotations

import numpy as np
import pytest

from furnace_wall.tasks.fill import count_points, fill_halo, fill_nearest
from tests.tasks.naive import fill_nearest_naive


def sparse_map(rng: np.random.Generator, n_z: int, n_t: int) -> tuple[np.ndarray, np.ndarray]:
    """Points on a jittered lattice of 2-3 pixels, a denser corner, a hole and a stray point."""
    counts = np.zeros((n_z, n_t), dtype=np.uint16)
    for i in range(0, n_z, 3):
        for j in range(0, n_t, 2):
            ii, jj = i + rng.integers(0, 2), j + rng.integers(0, 2)
            if ii < n_z:
                counts[ii, jj % n_t] += 1
    counts[: n_z // 3, : n_t // 4] += rng.integers(0, 3, (n_z // 3, n_t // 4)).astype(np.uint16)
    counts[n_z // 2: n_z // 2 + 8, n_t // 2: n_t // 2 + 10] = 0       # what no scan saw
    counts[n_z // 2 + 4, n_t // 2 + 5] = 1                             # one point in it
    values = rng.normal(0, 0.02, (n_z, n_t)).astype(np.float32)
    values[counts == 0] = np.nan
    values[0, :6] = np.float32(0.01) * np.array([1, -1, 1, -1, -0.0, 0.0], dtype=np.float32)
    return values, counts


def periodic(a: np.ndarray, c0: int, c1: int, halo: int) -> np.ndarray:
    return a[:, np.arange(c0 - halo, c1 + halo) % a.shape[1]]


@pytest.mark.parametrize(("radius", "k"), [(4, 4), (2, 4), (6, 1)])
def test_fill_matches_the_naive_rule(radius, k):
    values, counts = sparse_map(np.random.default_rng(radius), 23, 37)
    h = fill_halo(radius)
    got = fill_nearest(periodic(values, 0, 37, h), periodic(counts, 0, 37, h), halo=h,
                       max_radius_px=radius, neighbours=k)
    want = fill_nearest_naive(values, counts, radius, k)
    np.testing.assert_array_equal(got, want)
    # measured pixels keep their value; the lattice is covered, the hole mostly not
    m = counts > 0
    np.testing.assert_array_equal(got[m], values[m])
    if k == 4 and radius >= 4:
        assert np.isfinite(got).mean() > 0.9
        # what no scan saw is entered by one spacing at most: NaN stays inside the hole
        assert np.isnan(got[11:19, 18:28]).sum() >= 10


def test_band_by_band_is_the_whole_map():
    values, counts = sparse_map(np.random.default_rng(7), 40, 150)
    h = fill_halo(4)
    whole = fill_nearest(periodic(values, 0, 150, h), periodic(counts, 0, 150, h), halo=h,
                         max_radius_px=4)
    for width in (7, 32, 50):
        parts = [fill_nearest(periodic(values, c0, min(c0 + width, 150), h),
                              periodic(counts, c0, min(c0 + width, 150), h), halo=h,
                              max_radius_px=4)
                 for c0 in range(0, 150, width)]
        np.testing.assert_array_equal(np.concatenate(parts, axis=1), whole)


def test_a_dense_map_is_unchanged_and_an_isolated_point_fills_nothing():
    rng = np.random.default_rng(1)
    values = rng.normal(0, 0.01, (10, 12)).astype(np.float32)
    counts = np.ones((10, 12), dtype=np.uint16)
    out = fill_nearest(periodic(values, 0, 12, 8), periodic(counts, 0, 12, 8), halo=8)
    np.testing.assert_array_equal(out, values)
    lone = np.zeros((30, 40), dtype=np.uint16)
    lone[15, 20] = 1
    out = fill_nearest(np.full((30, 40), 0.02, np.float32), lone, halo=0)
    assert np.isfinite(out).sum() == 1


def test_count_points_counts_finite_differences():
    rng = np.random.default_rng(3)
    pixel = rng.integers(0, 50, 500).astype(np.int32)
    diff = rng.normal(0, 1, 500).astype(np.float32)
    diff[::7] = np.nan
    out = np.zeros(50, dtype=np.uint16)
    assert count_points(pixel, diff, out) == int(np.isfinite(diff).sum())
    want = np.zeros(50, dtype=np.int64)
    np.add.at(want, pixel[np.isfinite(diff)], 1)
    np.testing.assert_array_equal(out, want)
    sat = np.full(1, 65534, dtype=np.uint16)
    count_points(np.zeros(3, np.int32), np.zeros(3, np.float32), sat)
    assert sat[0] == 65535
    with pytest.raises(ValueError, match="uint16"):
        count_points(pixel, diff, np.zeros(50, dtype=np.int32))
