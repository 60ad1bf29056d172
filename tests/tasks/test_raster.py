"""Tests of the map grid and the min-|difference| scatter kernel against naive Python loops."""

from __future__ import annotations

import math

import numpy as np
import pytest

from furnace_wall.tasks.frame import AxisFrame
from furnace_wall.tasks.raster import (
    STRIP,
    MapGrid,
    band_order,
    band_strips,
    chunk_ids,
    cylindrical_finite,
    group_by_chunk,
    kept_differences,
    merge_min_abs,
    pixel_from_spacing,
    pixel_indices,
    plan_grid,
    rasterize_chunk,
    rasterize_min_abs,
    rasterize_pixels_min_abs,
    strips_to_block,
)

GRID = MapGrid(n_theta=37, n_z=23, z_min_m=-1.0, pixel_z_m=0.1)


# ----------------------------------------------------------------- naive references


def naive_pixel(theta: float, z: float, grid: MapGrid) -> tuple[int, int]:
    if not (math.isfinite(theta) and math.isfinite(z)):
        return -1, -1
    # the module's formula: multiplications by 1 / pixel_z_m and n_theta / (2 pi)
    r = math.floor((z - grid.z_min_m) * (1.0 / grid.pixel_z_m))
    if not 0 <= r < grid.n_z:
        return -1, -1
    c = math.floor(theta * (grid.n_theta / (2 * math.pi))) % grid.n_theta
    return r, c


def naive_raster(theta, z, diff, shape, grid, row0, col0, threshold):
    out = np.full(shape, np.nan, dtype=np.float32)
    best: dict[tuple[int, int], list[float]] = {}
    n = 0
    for t, zz, d in zip(theta.tolist(), z.tolist(), diff.tolist(), strict=True):
        if not (math.isfinite(d) and abs(d) <= threshold):
            continue
        r, c = naive_pixel(t, zz, grid)
        if r < 0 or not (row0 <= r < row0 + shape[0] and col0 <= c < col0 + shape[1]):
            continue
        n += 1
        best.setdefault((r - row0, c - col0), []).append(float(np.float32(d)))
    for (r, c), vals in best.items():
        # smallest |d|, ties -> the smaller value
        out[r, c] = min(vals, key=lambda v: (abs(v), v))
    return out, n


def random_points(rng, n, grid, *, diff_scale=0.2):
    theta = rng.uniform(0, 2 * np.pi, n)
    z = rng.uniform(grid.z_min_m - 0.3, grid.z_max_m + 0.3, n)
    diff = rng.normal(0, diff_scale, n)
    return theta, z, diff


# ----------------------------------------------------------------- the grid


def test_grid_geometry_and_roundtrip():
    g = GRID
    assert g.shape == (23, 37)
    assert g.pixel_theta_rad == pytest.approx(2 * np.pi / 37)
    assert g.z_max_m == pytest.approx(-1.0 + 2.3)
    np.testing.assert_allclose(g.theta_centers()[[0, -1]], [np.pi / 37, 2 * np.pi - np.pi / 37])
    np.testing.assert_allclose(g.z_centers()[[0, -1]], [-0.95, 1.25])
    assert MapGrid.from_dict(g.to_dict()) == g


def test_pixel_centres_bin_to_their_pixel():
    g = GRID
    tt, zz = np.meshgrid(g.theta_centers(), g.z_centers())
    rows, cols = pixel_indices(tt.ravel(), zz.ravel(), grid=g)
    rr, cc = np.meshgrid(np.arange(g.n_theta), np.arange(g.n_z))
    np.testing.assert_array_equal(rows, cc.ravel())
    np.testing.assert_array_equal(cols, rr.ravel())


def test_pixel_indices_match_naive_including_wrap_and_off_map():
    rng = np.random.default_rng(0)
    theta = rng.uniform(-7, 14, 500)
    z = rng.uniform(-2, 3, 500)
    theta[:3] = [np.nan, np.inf, 2 * np.pi]
    z[3:5] = [np.nan, -np.inf]
    rows, cols = pixel_indices(theta, z, grid=GRID)
    for i in range(theta.size):
        r, c = naive_pixel(theta[i], z[i], GRID)
        assert (rows[i], cols[i]) == (r, c if r >= 0 else -1), i


def test_grid_rejects_bad_values():
    with pytest.raises(ValueError, match="n_theta"):
        MapGrid(0, 10, 0.0, 0.01)
    with pytest.raises(ValueError, match="pixel_z_m"):
        MapGrid(10, 10, 0.0, -0.01)
    with pytest.raises(ValueError, match="z_min_m"):
        MapGrid(10, 10, float("nan"), 0.01)


def test_chunk_slices_cover_the_map_exactly_once():
    g = GRID
    shape = (5, 8)
    nr, nc = g.chunk_counts(shape)
    assert (nr, nc) == (5, 5)
    cover = np.zeros(g.shape, dtype=int)
    for i in range(nr):
        for j in range(nc):
            rs, cs = g.chunk_slices((i, j), shape)
            assert rs.stop - rs.start <= 5
            assert cs.stop - cs.start <= 8
            cover[rs, cs] += 1
            assert g.chunk_of_id(i * nc + j, shape) == (i, j)
    assert (cover == 1).all()
    assert g.chunk_slices((4, 4), shape) == (slice(20, 23), slice(32, 37))
    with pytest.raises(IndexError):
        g.chunk_slices((5, 0), shape)
    with pytest.raises(IndexError):
        g.chunk_of_id(25, shape)


def test_plan_grid_square_pixels():
    g = plan_grid(0.0, 10.0, 10.0 / (2 * np.pi), pixel_m=0.01)
    assert (g.n_theta, g.n_z) == (1000, 1000)
    assert g.pixel_z_m == 0.01
    assert g.z_min_m == 0.0
    g = plan_grid(1.0, 24.0, 6.5, pixel_m=0.0123)
    assert g.n_z == math.ceil(23.0 / 0.0123)
    assert g.n_theta == math.ceil(2 * np.pi * 6.5 / 0.0123)
    assert g.z_max_m >= 24.0
    with pytest.raises(ValueError, match="empty"):
        plan_grid(2.0, 1.0, 5.0, pixel_m=0.01)


def test_pixel_from_spacing():
    # the paper: 446 M points on a ~22 m x 40 m wall -> ~1.4 mm
    assert pixel_from_spacing(446_000_000, 22 * 40) == pytest.approx(math.sqrt(880 / 446e6))
    assert pixel_from_spacing(100, 100.0) == 0.0099  # 1 m spacing is clipped under 1 cm
    assert pixel_from_spacing(10**12, 1.0) == 0.001
    with pytest.raises(ValueError, match="n_points"):
        pixel_from_spacing(0, 1.0)


# ----------------------------------------------------------------- scatter


@pytest.mark.parametrize(
    ("row0", "col0", "shape"),
    [(0, 0, (23, 37)), (3, 5, (7, 11)), (20, 30, (3, 7)), (0, 36, (23, 1))],
)
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_rasterize_matches_naive(row0, col0, shape, dtype):
    rng = np.random.default_rng(row0 * 100 + col0)
    theta, z, diff = random_points(rng, 3000, GRID)
    theta, z, diff = theta.astype(dtype), z.astype(dtype), diff.astype(dtype)
    diff[::97] = np.nan
    diff[1::89] = np.inf
    out = np.full(shape, np.nan, dtype=np.float32)
    n = rasterize_min_abs(theta, z, diff, out, grid=GRID, row0=row0, col0=col0, threshold_m=0.3)
    expect, n_expect = naive_raster(theta, z, diff, shape, GRID, row0, col0, 0.3)
    np.testing.assert_array_equal(out, expect)
    assert n == n_expect
    assert n > 0


def test_threshold_and_non_finite_are_not_stored():
    g = MapGrid(4, 1, 0.0, 1.0)
    th = (np.arange(4) + 0.5) * g.pixel_theta_rad
    out = np.full((1, 4), np.nan, dtype=np.float32)
    n = rasterize_min_abs(
        th,
        np.full(4, 0.5),
        np.array([0.31, np.nan, -0.3, 0.0]),
        out,
        grid=g,
        row0=0,
        col0=0,
        threshold_m=0.3,
    )
    assert n == 2
    np.testing.assert_array_equal(out, np.array([[np.nan, np.nan, -0.3, 0.0]], dtype=np.float32))
    out[:] = np.nan
    rasterize_min_abs(
        th,
        np.full(4, 0.5),
        np.array([0.31, 0.5, 0.2, 1.0]),
        out,
        grid=g,
        row0=0,
        col0=0,
        threshold_m=np.inf,
    )
    np.testing.assert_allclose(out, [[0.31, 0.5, 0.2, 1.0]])


def test_ties_keep_the_negative_value_and_signed_zero():
    g = MapGrid(1, 1, 0.0, 1.0)
    for vals in ([0.01, -0.01], [-0.01, 0.01], [0.02, 0.01, -0.01, 0.05]):
        out = np.full((1, 1), np.nan, dtype=np.float32)
        n = len(vals)
        rasterize_min_abs(
            np.full(n, 1.0), np.full(n, 0.5), np.array(vals), out, grid=g, row0=0, col0=0
        )
        assert out[0, 0] == np.float32(-0.01)
    for vals in ([-0.0, 0.0], [0.0, -0.0]):
        out = np.full((1, 1), np.nan, dtype=np.float32)
        rasterize_min_abs(np.ones(2), np.full(2, 0.5), np.array(vals), out, grid=g, row0=0, col0=0)
        assert out[0, 0] == 0
        assert not np.signbit(out[0, 0])


def test_values_equal_in_float32_are_order_independent():
    # two float64 values that differ but round to float32 values of equal magnitude
    g = MapGrid(1, 1, 0.0, 1.0)
    a = 0.1
    vals = np.array([a, -np.nextafter(a, 1.0)])
    assert np.float32(vals[0]) == -np.float32(vals[1])
    res = set()
    for v in (vals, vals[::-1]):
        out = np.full((1, 1), np.nan, dtype=np.float32)
        rasterize_min_abs(np.ones(2), np.full(2, 0.5), v, out, grid=g, row0=0, col0=0)
        res.add(float(out[0, 0]))
    assert res == {float(-np.float32(a))}


def test_shuffle_and_tiling_give_identical_output():
    rng = np.random.default_rng(7)
    g = MapGrid(50, 30, 0.0, 0.1)
    theta, z, diff = random_points(rng, 20000, g, diff_scale=0.05)
    diff = np.round(diff, 3)  # many exact ties, both signs
    out = np.full(g.shape, np.nan, dtype=np.float32)
    rasterize_min_abs(theta, z, diff, out, grid=g, row0=0, col0=0)
    perm = rng.permutation(theta.size)
    out2 = np.full(g.shape, np.nan, dtype=np.float32)
    rasterize_min_abs(theta[perm], z[perm], diff[perm], out2, grid=g, row0=0, col0=0)
    assert out.tobytes() == out2.tobytes()
    # point tiles scattered into one block one after another, and merged from separate blocks
    out3 = np.full(g.shape, np.nan, dtype=np.float32)
    merged = np.full(g.shape, np.nan, dtype=np.float32)
    for part in np.array_split(perm, 7):
        rasterize_min_abs(theta[part], z[part], diff[part], out3, grid=g, row0=0, col0=0)
        tmp = np.full(g.shape, np.nan, dtype=np.float32)
        rasterize_min_abs(theta[part], z[part], diff[part], tmp, grid=g, row0=0, col0=0)
        merge_min_abs(merged, tmp)
    assert out3.tobytes() == out.tobytes()
    assert merged.tobytes() == out.tobytes()


def test_blocks_assemble_the_whole_map():
    rng = np.random.default_rng(3)
    theta, z, diff = random_points(rng, 5000, GRID)
    # plus points exactly on pixel edges, where block and map binning must still agree
    te, ze = np.meshgrid(
        np.arange(GRID.n_theta + 1) * GRID.pixel_theta_rad,
        GRID.z_min_m + np.arange(GRID.n_z + 1) * GRID.pixel_z_m,
    )
    theta = np.concatenate([theta, te.ravel()])
    z = np.concatenate([z, ze.ravel()])
    diff = np.concatenate([diff, rng.normal(0, 0.1, te.size)])
    whole = np.full(GRID.shape, np.nan, dtype=np.float32)
    rasterize_min_abs(theta, z, diff, whole, grid=GRID, row0=0, col0=0)
    shape = (6, 10)
    assembled = np.full(GRID.shape, np.nan, dtype=np.float32)
    nr, nc = GRID.chunk_counts(shape)
    for i in range(nr):
        for j in range(nc):
            rs, cs = GRID.chunk_slices((i, j), shape)
            assembled[rs, cs] = rasterize_chunk(
                theta, z, diff, grid=GRID, chunk=(i, j), chunk_shape=shape
            )
    assert assembled.tobytes() == whole.tobytes()
    # and chunk_ids puts every stored point in the chunk that stores it
    ids = chunk_ids(theta, z, grid=GRID, chunk_shape=shape)
    zeros = np.zeros_like(diff)
    for cid in np.unique(ids[ids >= 0]):
        rs, cs = GRID.chunk_slices(GRID.chunk_of_id(int(cid), shape), shape)
        block = np.full((rs.stop - rs.start, cs.stop - cs.start), np.nan, np.float32)
        n_in = rasterize_min_abs(theta, z, zeros, block, grid=GRID, row0=rs.start, col0=cs.start)
        assert n_in == (ids == cid).sum()
    # a strided view of the whole map as the block
    view = np.full(GRID.shape, np.nan, dtype=np.float32)
    rasterize_min_abs(theta, z, diff, view[4:17, 9:30], grid=GRID, row0=4, col0=9)
    np.testing.assert_array_equal(view[4:17, 9:30], whole[4:17, 9:30])
    assert np.isnan(view[:4]).all()


def test_rasterize_validates():
    out = np.full((5, 5), np.nan, dtype=np.float32)
    a = np.zeros(3)
    with pytest.raises(ValueError, match="leaves"):
        rasterize_min_abs(a, a, a, out, grid=GRID, row0=20, col0=0)
    with pytest.raises(ValueError, match="leaves"):
        rasterize_min_abs(a, a, a, out, grid=GRID, row0=0, col0=-1)
    with pytest.raises(ValueError, match="float32"):
        rasterize_min_abs(a, a, a, out.astype(np.float64), grid=GRID, row0=0, col0=0)
    with pytest.raises(ValueError, match="length"):
        rasterize_min_abs(a, a, np.zeros(4), out, grid=GRID, row0=0, col0=0)
    with pytest.raises(ValueError, match="threshold"):
        rasterize_min_abs(a, a, a, out, grid=GRID, row0=0, col0=0, threshold_m=-1.0)


# ----------------------------------------------------------------- chunk binning


def test_chunk_ids_and_grouping_match_naive():
    rng = np.random.default_rng(11)
    theta, z, _ = random_points(rng, 4000, GRID)
    theta[:5] = np.nan
    shape = (6, 10)
    _, nc = GRID.chunk_counts(shape)
    ids = chunk_ids(theta, z, grid=GRID, chunk_shape=shape)
    for i in range(theta.size):
        r, c = naive_pixel(theta[i], z[i], GRID)
        expect = -1 if r < 0 else (r // 6) * nc + c // 10
        assert ids[i] == expect
    assert (ids == -1).sum() > 5  # NaNs plus points above / below the map
    order, unique, offsets = group_by_chunk(ids)
    assert offsets[0] == 0
    assert offsets[-1] == (ids >= 0).sum() == order.size
    np.testing.assert_array_equal(unique, np.unique(ids[ids >= 0]))
    for j, u in enumerate(unique):
        np.testing.assert_array_equal(order[offsets[j] : offsets[j + 1]], np.flatnonzero(ids == u))
    # chunk membership agrees with the scatter kernel
    for j, u in enumerate(unique[:6]):
        sel = order[offsets[j] : offsets[j + 1]]
        chunk = GRID.chunk_of_id(int(u), shape)
        diff = np.zeros(sel.size)
        out = rasterize_chunk(theta[sel], z[sel], diff, grid=GRID, chunk=chunk, chunk_shape=shape)
        assert (
            np.count_nonzero(~np.isnan(out))
            == np.unique(np.stack(pixel_indices(theta[sel], z[sel], grid=GRID)), axis=1).shape[1]
        )


def test_group_by_chunk_edge_cases():
    order, unique, offsets = group_by_chunk(np.array([-1, -1], dtype=np.int64))
    assert order.size == unique.size == 0
    np.testing.assert_array_equal(offsets, [0])
    # huge sparse ids take the sorting path and give the same grouping
    ids = np.array([5, 10**9, -1, 5, 3, 10**9, 3], dtype=np.int64)
    order, unique, offsets = group_by_chunk(ids)
    np.testing.assert_array_equal(unique, [3, 5, 10**9])
    np.testing.assert_array_equal(order, [4, 6, 0, 3, 1, 5])
    np.testing.assert_array_equal(offsets, [0, 2, 4, 6])
    order2, unique2, offsets2 = group_by_chunk(np.array([5, 9, -1, 5, 3, 9, 3], dtype=np.int32))
    np.testing.assert_array_equal(order2, order)
    np.testing.assert_array_equal(offsets2, offsets)
    with pytest.raises(ValueError, match="integer"):
        group_by_chunk(np.zeros(3))


# ----------------------------------------------------------------- the raster pass


def test_cylindrical_finite_is_to_cylindrical_of_the_finite_points_bit_for_bit():
    rng = np.random.default_rng(11)
    frame = AxisFrame.from_arrays(np.array([500_123.4, 6_200_456.7, 12.3]),
                                  np.array([0.01, -0.02, 1.0]))
    xyz = rng.normal(0, 5, (37, 23, 3)) + np.array([500_123.4, 6_200_456.7, 15.0])
    xyz[rng.random((37, 23)) < 0.2] = np.nan
    xyz[0, 0, 0] = np.inf
    xyz[1, 1] = frame.point  # on the axis: theta of atan2(0, 0)
    theta, _z, _r = _assert_is_to_cylindrical_of_the_finite(frame, xyz,
                                                             cylindrical_finite(frame, xyz))
    assert np.all((theta >= 0) & (theta < 2 * np.pi))
    # the store's points as they are kept: float32 offsets from an origin, the same bits as
    # their world points made in float64 first
    origin = np.array([500_120.0, 6_200_450.0, 10.0])
    offsets = (xyz - origin).astype(np.float32)
    offsets[2, 2, 0] = -0.0
    _assert_is_to_cylindrical_of_the_finite(frame, offsets.astype(np.float64) + origin,
                                            cylindrical_finite(frame, offsets, origin))


def _assert_is_to_cylindrical_of_the_finite(frame, world, got):
    """``got`` (theta, z, r) is, bit for bit, ``frame.to_cylindrical`` of the world points
    whose x is finite."""
    flat = world.reshape(-1, 3)
    keep = np.isfinite(flat[:, 0])
    want = frame.to_cylindrical(flat[keep])
    assert got[0].size == keep.sum() > 0
    for g, w in zip(got, want, strict=True):
        assert g.tobytes() == w.tobytes()
    return got


def naive_bins(theta, z, diff, grid, band_cols, threshold):
    """(band, flat pixel in the band block, float32 diff) of every kept point, in input order."""
    out = []
    for t, zz, d in zip(theta.tolist(), z.tolist(), diff.tolist(), strict=True):
        if not (abs(d) <= threshold and abs(float(np.float32(d))) <= threshold):
            continue
        r, c = naive_pixel(t, zz, grid)
        if r < 0:
            continue
        b = c // band_cols
        cc = c - b * band_cols  # the band's strips of STRIP columns, each row after row
        out.append((b, (cc // STRIP) * grid.n_z * STRIP + r * STRIP + cc % STRIP, np.float32(d)))
    return out


def banded(theta, z, diff, band_cols, threshold=0.3):
    """``band_order`` then ``kept_differences``: (order, float32 diffs with NaN, kept count)."""
    order = band_order(theta, z, grid=GRID, band_cols=band_cols)
    d, kept = kept_differences(diff, order, threshold_m=threshold)
    return order, d, kept


@pytest.mark.parametrize("band_cols", [1, 5, 16, 37, 100])
def test_band_order_and_kept_differences_match_naive(band_cols):
    rng = np.random.default_rng(band_cols)
    theta, z, diff = random_points(rng, 4000, GRID)
    theta[::53] += 2 * np.pi   # wrapped back onto the map
    theta[1::61] = np.nan
    diff[::97] = np.nan
    # at the threshold in float64, over it once stored as float32: not kept
    assert np.float64(np.float32(0.3)) > 0.3
    diff[2::71] = 0.3
    order, d, kept = banded(theta, z, diff, band_cols)
    # every point on the map, whatever its difference
    on_map = naive_bins(theta, z, np.zeros_like(diff), GRID, band_cols, 1.0)
    n_bands = -(-GRID.n_theta // band_cols)
    assert order.counts.tolist() == [sum(1 for b, _, _ in on_map if b == k)
                                     for k in range(n_bands)]
    bands = np.repeat(np.arange(n_bands), order.counts)
    # grouped by band, input order within a band
    assert list(zip(bands.tolist(), order.pixel.tolist(), strict=True)) == [
        (b, p) for b, p, _ in sorted(on_map, key=lambda x: x[0])]
    assert np.all(np.diff(order.index)[np.diff(bands) == 0] > 0)
    # the kept ones are exactly the naive kept points, NaN in place of the others
    want = naive_bins(theta, z, diff, GRID, band_cols, 0.3)
    ok = np.isfinite(d)
    assert kept == ok.sum() == len(want)
    assert list(zip(bands[ok].tolist(), order.pixel[ok].tolist(), d[ok].tolist(),
                    strict=True)) == [(b, p, float(x)) for b, p, x in
                                      sorted(want, key=lambda x: x[0])]
    np.testing.assert_array_equal(d[ok], diff[order.index[ok]].astype(np.float32))
    assert order.pixel.dtype == np.int32 and d.dtype == np.float32


def test_banded_pixels_rasterise_like_rasterize_min_abs():
    rng = np.random.default_rng(5)
    theta, z, diff = random_points(rng, 20000, GRID, diff_scale=0.1)
    diff = np.round(diff, 3)  # exact ties of both signs
    diff[::7] = -0.0
    diff[1::13] = 0.3  # kept in float64, not once stored as float32 (0.30000001)
    whole = np.full(GRID.shape, np.nan, dtype=np.float32)
    # the float32 differences, as the banded pass stores them, on the float64 coordinates
    n_whole = rasterize_min_abs(theta, z, diff.astype(np.float32), whole, grid=GRID, row0=0,
                                col0=0, threshold_m=0.3)
    for band_cols in (6, 37):
        order, d, kept = banded(theta, z, diff, band_cols)
        start = np.concatenate([[0], np.cumsum(order.counts)])
        parts, stored = [], 0
        for b in range(order.counts.size):
            c0 = b * band_cols
            width = min(band_cols, GRID.n_theta - c0)
            block = band_strips(GRID.n_z, width)
            sel = slice(start[b], start[b + 1])
            # in two halves, as from two staged tiles
            half = (start[b] + start[b + 1]) // 2
            stored += rasterize_pixels_min_abs(order.pixel[start[b]:half],
                                               d[start[b]:half], block)
            stored += rasterize_pixels_min_abs(order.pixel[half:sel.stop],
                                               d[half:sel.stop], block)
            parts.append(strips_to_block(block, width))
        assert stored == kept == n_whole
        assert np.concatenate(parts, axis=1).tobytes() == whole.tobytes()


def test_band_strips_hold_the_block_column_strip_by_column_strip():
    rng = np.random.default_rng(2)
    for width in (1, STRIP - 1, STRIP, 2 * STRIP + 3):
        block = rng.normal(size=(7, width)).astype(np.float32)
        strips = band_strips(7, width)
        assert strips.shape == (-(-width // STRIP), 7, STRIP) and np.isnan(strips).all()
        for r in range(7):
            for c in range(width):
                strips[c // STRIP, r, c % STRIP] = block[r, c]
        back = strips_to_block(strips, width)
        assert back.flags.c_contiguous and back.tobytes() == block.tobytes()


def test_banded_raster_validates():
    order, d, _ = banded(np.array([0.1]), np.array([0.0]), np.array([0.01]), 10)
    block = band_strips(GRID.n_z, 10)
    with pytest.raises(ValueError, match="outside the block"):
        rasterize_pixels_min_abs(np.array([block.size], np.int32), d, block)
    with pytest.raises(ValueError, match="int32"):
        rasterize_pixels_min_abs(order.pixel.astype(np.int64), d, block)
    with pytest.raises(ValueError, match="C-contiguous"):
        rasterize_pixels_min_abs(order.pixel, d, block[:, :, ::2])
    with pytest.raises(ValueError, match="band_cols"):
        band_order(np.zeros(1), np.zeros(1), grid=GRID, band_cols=0)
    with pytest.raises(ValueError, match="threshold_m"):
        kept_differences(np.zeros(1), order, threshold_m=-1.0)
    with pytest.raises(ValueError, match="indexes more"):
        kept_differences(np.zeros(0), order, threshold_m=0.3)


def test_nan_differences_never_change_a_pixel():
    block = np.full((2, 3), np.nan, np.float32)
    block[0, 0] = 0.02
    pix = np.array([0, 0, 4, 4], np.int32)
    n = rasterize_pixels_min_abs(pix, np.array([np.nan, 0.05, np.nan, np.nan], np.float32), block)
    assert n == 1
    assert block[0, 0] == np.float32(0.02) and np.isnan(block[1, 1])
