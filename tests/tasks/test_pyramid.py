"""Tests of the NaN-aware 2 x 2 mean and the pyramid level shapes."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from furnace_wall.tasks.pyramid import downsample2, pyramid_shapes, source_slices


def naive_downsample2(a: np.ndarray) -> np.ndarray:
    h, w = a.shape
    out = np.full(((h + 1) // 2, (w + 1) // 2), np.nan)
    for i in range(out.shape[0]):
        for j in range(out.shape[1]):
            vals = [
                float(a[r, c])
                for r in range(2 * i, min(2 * i + 2, h))
                for c in range(2 * j, min(2 * j + 2, w))
                if math.isfinite(a[r, c])
            ]
            if vals:
                out[i, j] = sum(vals) / len(vals)
    return out


def random_map(rng, shape, nan_fraction=0.4, dtype=np.float32):
    a = rng.normal(0, 0.02, shape).astype(dtype)
    a[rng.random(shape) < nan_fraction] = np.nan
    return a


@pytest.mark.parametrize("shape", [(1, 1), (1, 7), (5, 1), (6, 8), (7, 9), (13, 4)])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_downsample2_matches_naive(shape, dtype):
    rng = np.random.default_rng(sum(shape))
    a = random_map(rng, shape, dtype=dtype)
    got = downsample2(a)
    assert got.dtype == dtype
    assert got.shape == ((shape[0] + 1) // 2, (shape[1] + 1) // 2)
    np.testing.assert_allclose(got, naive_downsample2(a), rtol=1e-6, equal_nan=True)


@pytest.mark.parametrize("shape", [(2, 2), (6, 8), (7, 9), (31, 30), (64, 65)])
def test_downsample2_is_the_row_order_float64_mean_bit_for_bit(shape):
    """Every cell is sum(finite values, row by row, in float64) / count, rounded once to the
    block's dtype: the unrolled full cells and the edge cells alike, signed zeros included."""
    rng = np.random.default_rng(shape[0] * 100 + shape[1])
    a = random_map(rng, shape)
    a[::3, ::2] = -0.0
    a[1::5, :] = np.inf
    want = np.full(((shape[0] + 1) // 2, (shape[1] + 1) // 2), np.nan, np.float32)
    for i in range(want.shape[0]):
        for j in range(want.shape[1]):
            vals = [float(v) for v in a[2 * i:2 * i + 2, 2 * j:2 * j + 2].ravel()
                    if np.isfinite(v)]
            if vals:
                s = 0.0
                for v in vals:
                    s += v
                want[i, j] = np.float32(s / len(vals))
    assert downsample2(a).tobytes() == want.tobytes()


def test_downsample2_known_values():
    a = np.array([[1.0, np.nan, 5.0], [3.0, np.nan, np.nan], [np.nan, np.nan, -2.0]])
    np.testing.assert_array_equal(downsample2(a), [[2.0, 5.0], [np.nan, -2.0]])
    assert np.isnan(downsample2(np.full((4, 4), np.nan, np.float32))).all()
    # sign meaning: scaffolding next to wearing averages towards the majority
    np.testing.assert_allclose(downsample2(np.array([[-0.04, -0.04], [-0.04, 0.04]])), [[-0.02]])
    assert downsample2(np.arange(4).reshape(2, 2)).dtype == np.float64  # ints -> float64


@settings(max_examples=60, deadline=None)
@given(
    h=st.integers(1, 40),
    w=st.integers(1, 40),
    seed=st.integers(0, 2**16),
    r0=st.integers(0, 20),
    c0=st.integers(0, 20),
    dh=st.integers(1, 20),
    dw=st.integers(1, 20),
)
def test_even_aligned_sub_block_matches_whole(h, w, seed, r0, c0, dh, dw):
    rng = np.random.default_rng(seed)
    a = random_map(rng, (h, w))
    r0, c0 = 2 * (r0 % ((h + 1) // 2)), 2 * (c0 % ((w + 1) // 2))
    r1, c1 = min(r0 + 2 * dh, h), min(c0 + 2 * dw, w)  # even length, or up to the array's end
    whole = downsample2(a)
    part = downsample2(a[r0:r1, c0:c1])
    assert part.tobytes() == whole[r0 // 2 : (r1 + 1) // 2, c0 // 2 : (c1 + 1) // 2].tobytes()


def test_chunkwise_level_equals_whole_level():
    rng = np.random.default_rng(5)
    level0 = random_map(rng, (53, 71))
    whole = downsample2(level0)
    ch, cw = 8, 11
    built = np.full(whole.shape, -99.0, dtype=np.float32)
    for i in range(-(-whole.shape[0] // ch)):
        for j in range(-(-whole.shape[1] // cw)):
            src = source_slices((i, j), (ch, cw), level0.shape)
            block = downsample2(level0[src])
            rows = slice(i * ch, min((i + 1) * ch, whole.shape[0]))
            cols = slice(j * cw, min((j + 1) * cw, whole.shape[1]))
            assert block.shape == (rows.stop - rows.start, cols.stop - cols.start)
            built[rows, cols] = block
    assert built.tobytes() == whole.tobytes()
    with pytest.raises(IndexError):
        source_slices((4, 0), (ch, cw), level0.shape)


@pytest.mark.parametrize("chunk", [(4, 0), (0, 4), (0, 7), (3, 5), (-1, 0), (0, -1), (9, 9)])
def test_a_chunk_outside_the_level_is_refused(chunk):
    """Of a 53 x 71 level in chunks of 8 x 11 (level 1: 27 x 36, 4 x 4 chunks), only chunks
    (0..3, 0..3) exist: every other one, along either axis, is an IndexError naming it."""
    with pytest.raises(IndexError, match=rf"chunk \({chunk[0]}, {chunk[1]}\) is outside the level "
                       r"made from \(53, 71\)"):
        source_slices(chunk, (8, 11), (53, 71))
    assert source_slices((3, 3), (8, 11), (53, 71)) == (slice(48, 53), slice(66, 71))
    for bad in ((0, 11), (8, 0), (-8, 11)):
        with pytest.raises(ValueError, match="chunk_shape must be positive"):
            source_slices((0, 0), bad, (53, 71))


@pytest.mark.parametrize(
    ("shape", "expect"),
    [
        ((256, 100), [(256, 100)]),
        ((257, 3), [(257, 3), (129, 2)]),
        ((1000, 2000), [(1000, 2000), (500, 1000), (250, 500), (125, 250)]),
    ],
)
def test_pyramid_shapes_known(shape, expect):
    assert pyramid_shapes(shape) == expect


@given(h=st.integers(1, 10**6), w=st.integers(1, 10**6), tile=st.sampled_from([1, 64, 256]))
def test_pyramid_shapes_halve_until_one_tile(h, w, tile):
    shapes = pyramid_shapes((h, w), tile)
    assert shapes[0] == (h, w)
    assert max(shapes[-1]) <= tile
    for (a, b), (c, d) in zip(shapes, shapes[1:], strict=False):
        assert (c, d) == (math.ceil(a / 2), math.ceil(b / 2))
        assert max(a, b) > tile  # no level is made past the first that fits in a tile


@pytest.mark.parametrize(("shape", "tile"), [((0, 5), 256), ((5, 0), 256), ((-1, 3), 256),
                                             ((0, 0), 256), ((5, 5), 0), ((5, 5), -2)])
def test_an_empty_map_or_tile_is_refused(shape, tile):
    with pytest.raises(ValueError, match="must be positive"):
        pyramid_shapes(shape, tile)


def test_one_pixel_chunks_and_tiles_are_sizes_like_any_other():
    assert source_slices((2, 3), (1, 1), (5, 7)) == (slice(4, 5), slice(6, 7))  # the last row
    assert source_slices((0, 1), (3, 1), (5, 3)) == (slice(0, 5), slice(2, 3))
    assert pyramid_shapes((5, 3), 1) == [(5, 3), (3, 2), (2, 1), (1, 1)]


@pytest.mark.parametrize(("chunk", "source", "last"), [
    ((3, 0), (48, 71), (2, 0)),   # rows: 2 * 3 * 8 = 48, the level's height
    ((0, 3), (53, 66), (0, 2)),   # columns: 2 * 3 * 11 = 66, its width
])
def test_the_chunk_that_starts_at_the_levels_end_is_outside(chunk, source, last):
    with pytest.raises(IndexError, match="is outside the level"):
        source_slices(chunk, (8, 11), source)
    rows, cols = source_slices(last, (8, 11), source)
    assert (rows.stop, cols.stop) == (min(rows.start + 16, source[0]), min(cols.start + 22, source[1]))
    assert rows.stop <= source[0] and cols.stop <= source[1]


def test_a_tall_odd_map_has_its_last_row_of_cells():
    """An odd height of more than 512 rows (the last row of cells past index 256)."""
    rng = np.random.default_rng(11)
    a = random_map(rng, (517, 5), dtype=np.float64)
    np.testing.assert_array_equal(downsample2(a), naive_downsample2(a))


@pytest.mark.parametrize("shape", [(4,), (2, 2, 2), ()])
def test_a_block_that_is_not_2d_is_refused(shape):
    with pytest.raises(ValueError, match="block must be 2-D"):
        downsample2(np.zeros(shape))


@pytest.mark.parametrize("dtype", [np.int32, np.int64, np.bool_, np.float16, np.longdouble])
def test_other_dtypes_are_averaged_in_float64(dtype):
    a = (np.arange(12).reshape(3, 4) % 3).astype(dtype)
    got = downsample2(a)
    assert got.dtype == np.float64
    np.testing.assert_array_equal(got, naive_downsample2(a.astype(np.float64)))
