"""The raster's angle wrapping at and around 0 and 2 pi, and its tie rule, against exact oracles.

The column oracle takes the binning product ``theta * (n_theta / (2 pi))`` in float64 (the
module's stated formula) and wraps it with exact rational arithmetic; the only rounding left is
the one that stores the wrapped value as a float64, which can round a column coordinate just
below ``n_theta`` up to ``n_theta``, and that is column 0 (the wall is periodic). The keep rule
oracle is a plain loop over each pixel's values.
"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest

from furnace_wall.tasks.raster import (
    MapGrid,
    band_order,
    band_strips,
    chunk_ids,
    merge_min_abs,
    pixel_indices,
    rasterize_min_abs,
    rasterize_pixels_min_abs,
)

TAU = 2.0 * math.pi


def oracle_col(theta: float, n_theta: int) -> int | None:
    """Column of ``theta`` (any float): the float64 product wrapped exactly into [0, n_theta),
    stored as a float64 (n_theta after rounding is column 0); None when not finite."""
    t = float(theta) * (n_theta / TAU)
    if not math.isfinite(t):
        return None
    exact = Fraction(t)
    wrapped = exact - n_theta * math.floor(exact / n_theta)
    stored = float(wrapped)  # round to nearest: a tiny negative t becomes n_theta
    if stored >= n_theta:
        stored -= n_theta
    return math.floor(stored)


def near(v: float, dtype: type) -> list[float]:
    """``v`` in ``dtype`` and its neighbours a few ulps either side, as float64 values."""
    x = dtype(v)
    out = [x]
    lo = hi = x
    for _ in range(3):
        lo = np.nextafter(lo, dtype(-np.inf))
        hi = np.nextafter(hi, dtype(np.inf))
        out += [lo, hi]
    return [float(o) for o in out]


def probe_thetas(dtype: type) -> np.ndarray:
    """Angles at and around 0, 2 pi and their multiples, in ``dtype``."""
    vals = [-1e-20, 1e-20, -0.0, 0.0, -1e-300, 1e-300, -5e-324, 5e-324, -1e-45, 1e-45,
            -1e-7, 1e-7]
    for base in (0.0, TAU, -TAU, 2 * TAU, -2 * TAU, 100 * TAU, TAU / 2):
        vals += near(base, dtype)
    vals += [TAU - 1e-16, TAU + 1e-16, -TAU + 1e-16, -TAU - 1e-16]
    return np.array(vals, dtype=np.float64).astype(dtype)


GRIDS = [MapGrid(1000, 4, 0.0, 1.0), MapGrid(997, 4, 0.0, 1.0), MapGrid(4096, 4, 0.0, 1.0),
         MapGrid(3, 4, 0.0, 1.0)]


def _oracle_cols(theta: np.ndarray, grid: MapGrid) -> np.ndarray:
    return np.array([oracle_col(float(t), grid.n_theta) for t in theta])


@pytest.mark.parametrize("grid", GRIDS, ids=lambda g: f"n{g.n_theta}")
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_columns_at_and_around_0_and_2pi_match_the_exact_wrap(dtype: type, grid: MapGrid) -> None:
    theta = probe_thetas(dtype)
    z = np.full(theta.shape, 0.5, dtype=dtype)
    rows, cols = pixel_indices(theta, z, grid=grid)
    want = _oracle_cols(theta, grid)
    # every finite angle is on the map: wrapped, never dropped
    assert np.all(rows == 0)
    np.testing.assert_array_equal(cols, want)
    assert np.all((cols >= 0) & (cols < grid.n_theta))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_a_tiny_negative_angle_is_column_0(dtype: type) -> None:
    """theta = -1e-20 (and the smallest negative float) is 2 pi after the wrap: column 0."""
    grid = MapGrid(1000, 2, 0.0, 1.0)
    theta = np.array([-1e-20, np.nextafter(dtype(0), dtype(-1)), -0.0], dtype=dtype)
    rows, cols = pixel_indices(theta, np.zeros(3, dtype=dtype), grid=grid)
    np.testing.assert_array_equal(rows, [0, 0, 0])
    np.testing.assert_array_equal(cols, [0, 0, 0])


@pytest.mark.parametrize("grid", GRIDS[:3], ids=lambda g: f"n{g.n_theta}")
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_every_kernel_puts_a_wrapped_angle_in_the_oracle_column(dtype: type,
                                                               grid: MapGrid) -> None:
    """The block scatter, the chunk ids and the band order wrap as the oracle does (they
    test the block's edges before wrapping, each in its own code)."""
    theta = probe_thetas(dtype)
    n = theta.size
    z = np.full(n, 0.5, dtype=dtype)
    want = _oracle_cols(theta, grid)
    # the scatter: each point alone into a full-width block, found in its oracle column
    for i in range(n):
        out = np.full((grid.n_z, grid.n_theta), np.nan, dtype=np.float32)
        stored = rasterize_min_abs(theta[i:i + 1], z[i:i + 1], np.array([0.01], dtype=dtype), out,
                                   grid=grid, row0=0, col0=0)
        assert stored == 1, f"theta {theta[i]!r} dropped"
        assert np.argwhere(np.isfinite(out)).tolist() == [[0, want[i]]], f"theta {theta[i]!r}"
    # the same into a block of the last ten columns and one of the first ten
    for col0 in (0, grid.n_theta - 10):
        out = np.full((grid.n_z, 10), np.nan, dtype=np.float32)
        stored = rasterize_min_abs(theta, z, np.full(n, 0.01, dtype=dtype), out, grid=grid,
                                   row0=0, col0=col0)
        inside = (want >= col0) & (want < col0 + 10)
        assert stored == int(inside.sum())
        np.testing.assert_array_equal(np.flatnonzero(np.isfinite(out[0])),
                                      np.unique(want[inside]) - col0)
    ids = chunk_ids(theta, z, grid=grid, chunk_shape=(4, 100))
    np.testing.assert_array_equal(ids, want // 100)
    order = band_order(theta, z, grid=grid, band_cols=64)
    assert order.index.size == n
    bands = np.repeat(np.arange(order.counts.size), order.counts)
    np.testing.assert_array_equal(bands, (want // 64)[order.index])


# ------------------------------------------------------------------------------ tie rule


def naive_keep(values: list[float]) -> float:
    """The value a pixel keeps: the smallest under (|d|, d) of its finite float32 values, -0.0
    as +0.0; NaN when there is none."""
    best = math.nan
    for v in values:
        v = float(np.float32(v))
        if v != v:
            continue
        v = v + 0.0  # -0.0 -> +0.0
        if best != best or (abs(v), v) < (abs(best), best):
            best = v
    return best


def tie_points(rng: np.random.Generator, n: int, n_pixels: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel indices and float32 values drawn from a set full of ties (+-d, +-0.0, NaN)."""
    choices = np.array([0.01, -0.01, 0.02, -0.02, 0.0, -0.0, np.nan, 0.005, -0.005],
                       dtype=np.float32)
    return (rng.integers(0, n_pixels, n).astype(np.int32),
            choices[rng.integers(0, choices.size, n)])


@pytest.mark.parametrize("seed", range(5))
def test_pixel_scatter_keeps_the_negative_of_a_tie(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n_z, width = 7, 37
    pix, diff = tie_points(rng, 600, n_z * width)
    strips = band_strips(n_z, width)
    stored = rasterize_pixels_min_abs(pix, diff, strips)
    flat = strips.reshape(-1)
    assert stored == int(np.isfinite(diff).sum())
    for k in range(flat.size):
        want = naive_keep(diff[pix == k].tolist())
        got = float(flat[k])
        assert (got == want and math.copysign(1, got) == math.copysign(1, want)) or (
            got != got and want != want), f"pixel {k}: {got} != {want}"


@pytest.mark.parametrize("seed", range(3))
def test_block_scatter_and_merge_keep_the_negative_of_a_tie(seed: int) -> None:
    """The same rule in the (theta, z) scatter and in the merge of two blocks."""
    rng = np.random.default_rng(seed)
    grid = MapGrid(50, 6, 0.0, 1.0)
    n = 900
    pix, diff = tie_points(rng, n, grid.n_z * grid.n_theta)
    row, col = np.divmod(pix.astype(np.int64), grid.n_theta)
    theta = (col + 0.5) * (TAU / grid.n_theta)
    z = row + 0.5
    out = np.full(grid.shape, np.nan, dtype=np.float32)
    rasterize_min_abs(theta, z, diff, out, grid=grid, row0=0, col0=0)
    half = n // 2
    a = np.full(grid.shape, np.nan, dtype=np.float32)
    b = np.full(grid.shape, np.nan, dtype=np.float32)
    rasterize_min_abs(theta[:half], z[:half], diff[:half], a, grid=grid, row0=0, col0=0)
    rasterize_min_abs(theta[half:], z[half:], diff[half:], b, grid=grid, row0=0, col0=0)
    merged = merge_min_abs(b, a)
    for r in range(grid.n_z):
        for c in range(grid.n_theta):
            want = naive_keep(diff[(row == r) & (col == c)].tolist())
            for got in (float(out[r, c]), float(merged[r, c])):
                assert (got == want and math.copysign(1, got) == math.copysign(1, want)) or (
                    got != got and want != want), f"pixel {(r, c)}: {got} != {want}"
