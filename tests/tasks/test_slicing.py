"""Tests of furnace_wall.tasks.slicing: the naive reference, tile splits, and geometry with known truth."""

from __future__ import annotations

import math

import numba
import numpy as np
import pytest

from furnace_wall.tasks.slicing import Sections, slice_grid, sort_by_plane, sort_offsets_by_plane, tile_block_range

try:  # run as `python -m pytest` from the repository root, or with tests/ as packages
    from tests.helpers.naive import slice_grid_naive
except ImportError:  # pytest's rootdir-less import of tests/tasks
    from naive import slice_grid_naive  # type: ignore[no-redef]

H = 0.05


# --------------------------------------------------------------------------------------------
# grids


def _wall_grid(rng: np.random.Generator, cols: int = 13, rows: int = 17, z0: float = 0.0,
               radius_m: float = 3.0, jumps: float = 0.1, missing: float = 0.1,
               snap: float = 0.1, h: float = H) -> np.ndarray:
    """A rough wall seen from a scanner at (0, 0, z0), with depth jumps, holes, snapped z."""
    az = np.linspace(0.0, 1.3, cols)[:, None]
    el = np.linspace(-0.5, 0.5, rows)[None, :]
    r = radius_m * (1.0 + 0.03 * rng.standard_normal((cols, rows)))
    far = rng.random((cols, rows)) < jumps
    r[far] *= rng.uniform(1.8, 3.0, far.sum())
    near = rng.random((cols, rows)) < jumps / 2
    r[near] *= 0.3
    xyz = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az),
                    z0 + r * np.sin(el)], axis=-1)
    # some heights exactly on a plane, or one ulp either side of one
    s = rng.random((cols, rows)) < snap
    k = np.round(xyz[..., 2] / h)
    on = k * h
    which = rng.integers(0, 3, (cols, rows))
    on = np.where(which == 1, np.nextafter(on, np.inf), on)
    on = np.where(which == 2, np.nextafter(on, -np.inf), on)
    xyz[..., 2] = np.where(s, on, xyz[..., 2])
    # missing returns: all three coordinates, or only one
    gone = rng.random((cols, rows)) < missing
    xyz[gone] = np.nan
    one = rng.random((cols, rows)) < missing / 3
    xyz[one, rng.integers(0, 3)] = np.nan
    return xyz


def _ray_to_cylinder(sx: float, sy: float, az: np.ndarray, radius_m: float) -> np.ndarray:
    """Horizontal distance from (sx, sy) along azimuth az to a circle of radius_m at 0."""
    ux, uy = np.cos(az), np.sin(az)
    b = sx * ux + sy * uy
    return -b + np.sqrt(b * b - (sx * sx + sy * sy - radius_m**2))


def _cylinder_scan(cols: int, rows: int, radius_m: float, scanner: tuple[float, float, float],
                   el_range: tuple[float, float]) -> np.ndarray:
    """Equal-angle grid (azimuth x elevation) from scanner onto a vertical cylinder at 0."""
    sx, sy, sz = scanner
    az = np.arange(cols) * (2 * np.pi / cols)
    el = np.linspace(*el_range, rows)
    d = _ray_to_cylinder(sx, sy, az, radius_m)[:, None]
    x = sx + d * np.cos(az)[:, None]
    y = sy + d * np.sin(az)[:, None]
    z = sz + d * np.tan(el)[None, :]
    return np.stack(np.broadcast_arrays(x, y, z), axis=-1).copy()


def _as_tuple(s: Sections) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return s.xyz, s.plane, s.column


def _assert_same(a: Sections, b: Sections) -> None:
    assert a.xyz.dtype == np.float64
    assert a.plane.dtype == np.int64
    assert a.column.dtype == np.int32
    assert np.array_equal(a.xyz, b.xyz)
    assert np.array_equal(a.plane, b.plane)
    assert np.array_equal(a.column, b.column)


def _tiled(xyz: np.ndarray, width: int, **kw: float) -> Sections:
    cols = xyz.shape[0]
    parts = []
    for c0 in range(0, cols, width):
        c1 = min(c0 + width, cols)
        lo, hi = tile_block_range(c0, c1, cols)
        block = xyz[lo:hi].copy()  # the tile sees nothing outside its block
        parts.append(slice_grid(block, owned=(c0, c1), block_start=lo, total_columns=cols, **kw))
    return Sections.concatenate(parts)


# --------------------------------------------------------------------------------------------
# against the naive reference


@pytest.fixture(params=[1, 2], ids=["one-thread", "two-threads"])
def numba_threads(request):
    """Run the test on one numba thread (the one-pass kernel, as on a Dask worker) and on two
    (the two-pass parallel kernels)."""
    n = request.param
    if n > numba.config.NUMBA_NUM_THREADS:
        # on fewer cores numba starts fewer threads; NUMBA_NUM_THREADS=2 runs these anyway
        pytest.skip(f"numba has {numba.config.NUMBA_NUM_THREADS} thread(s), the test needs {n}")
    before = numba.get_num_threads()
    numba.set_num_threads(n)
    try:
        assert numba.get_num_threads() == n
        yield n
    finally:
        numba.set_num_threads(before)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("z0", [0.0, -2.3, 401.7])
def test_matches_naive_on_rough_walls(seed: int, z0: float, numba_threads: int) -> None:
    rng = np.random.default_rng(seed)
    xyz = _wall_grid(rng, z0=z0)
    for h, f in [(H, 4.0), (0.13, 2.5), (0.01, 4.0)]:
        got = slice_grid(xyz, interval_m=h, jump_factor=f)
        ref = slice_grid_naive(xyz, h, f)
        assert len(got) > 20
        assert np.array_equal(got.xyz, ref[0])
        assert np.array_equal(got.plane, ref[1])
        assert np.array_equal(got.column, ref[2])


@pytest.mark.parametrize("seed", range(4))
def test_matches_naive_on_random_points(seed: int, numba_threads: int) -> None:
    rng = np.random.default_rng(100 + seed)
    xyz = rng.standard_normal((11, 7, 3)) * np.array([1.0, 1.0, 0.3])
    xyz[rng.random((11, 7)) < 0.15] = np.nan
    for f in (4.0, 1.5, np.inf):
        got = slice_grid(xyz, interval_m=0.07, jump_factor=f)
        ref = slice_grid_naive(xyz, 0.07, f)
        assert np.array_equal(got.xyz, ref[0])
        assert np.array_equal(got.plane, ref[1])
        assert np.array_equal(got.column, ref[2])


def test_jump_rule_removes_some_edges_on_rough_walls() -> None:
    # the injected jumps matter: a check that the naive comparison exercises the rule
    xyz = _wall_grid(np.random.default_rng(7), jumps=0.15)
    kept = slice_grid(xyz)
    everything = slice_grid(xyz, jump_factor=np.inf)
    assert len(kept) < len(everything)
    assert np.array_equal(slice_grid_naive(xyz, H, np.inf)[1], everything.plane)


# --------------------------------------------------------------------------------------------
# tiles and threads


@pytest.mark.parametrize("width", [1, 2, 3, 5, 7, 13, 40])
@pytest.mark.parametrize("z0", [0.0, 250.3])
def test_tiles_concatenate_to_whole_grid(width: int, z0: float, numba_threads: int) -> None:
    rng = np.random.default_rng(width)
    for cols, rows in [(13, 17), (31, 6)]:
        xyz = _wall_grid(rng, cols=cols, rows=rows, z0=z0, snap=0.3)
        whole = slice_grid(xyz)
        assert len(whole) > 0
        _assert_same(_tiled(xyz, width), whole)


def test_tile_of_a_larger_block_equals_tile_of_its_halo() -> None:
    xyz = _wall_grid(np.random.default_rng(3), cols=20, rows=9)
    whole = slice_grid(xyz)
    part = slice_grid(xyz, owned=(6, 11))
    keep = (whole.column >= 6) & (whole.column < 11)
    assert np.array_equal(part.xyz, whole.xyz[keep])
    assert np.array_equal(part.plane, whole.plane[keep])
    lo, hi = tile_block_range(6, 11, 20)
    assert (lo, hi) == (5, 13)
    _assert_same(slice_grid(xyz[lo:hi], owned=(6, 11), block_start=lo, total_columns=20), part)


def test_tile_block_range() -> None:
    assert tile_block_range(0, 4, 10) == (0, 6)
    assert tile_block_range(4, 8, 10) == (3, 10)
    assert tile_block_range(8, 10, 10) == (7, 10)
    assert tile_block_range(3, 3, 10) == (2, 5)
    with pytest.raises(ValueError, match="not inside"):
        tile_block_range(5, 11, 10)
    with pytest.raises(ValueError, match="not inside"):
        tile_block_range(-1, 2, 10)


def test_one_and_two_threads_give_the_same_output() -> None:
    if numba.config.NUMBA_NUM_THREADS < 2:
        pytest.skip("numba has one thread")
    xyz = _wall_grid(np.random.default_rng(11), cols=257, rows=33)
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one = slice_grid(xyz)
        numba.set_num_threads(2)
        two = slice_grid(xyz)
    finally:
        numba.set_num_threads(before)
    assert len(one) > 1000
    _assert_same(one, two)


# --------------------------------------------------------------------------------------------
# geometry with known truth


def test_cylinder_sections_lie_on_the_radius_and_the_planes() -> None:
    radius, cols, rows = 6.0, 360, 80
    scanner = (1.1, -0.7, 110.0)
    xyz = _cylinder_scan(cols, rows, radius, scanner, (-0.9, 1.0))
    s = slice_grid(xyz)
    assert np.array_equal(s.xyz[:, 2], s.plane * H)  # exactly on the planes
    r = np.hypot(s.xyz[:, 0], s.xyz[:, 1])
    # a section point lies on an edge; an edge is a chord of the circle below or above it
    # (vertical edges are vertical segments on the wall), so R >= r >= sqrt(R^2 - L^2 / 4)
    # with L the longest horizontal (x, y) length of an edge between columns
    horiz = np.hypot(*(xyz[1:, :, :2] - xyz[:-1, :, :2]).transpose(2, 0, 1))
    chord = float(horiz.max())
    r_min = math.sqrt(radius**2 - chord**2 / 4)
    assert radius - r_min < 2e-3
    assert r.max() <= radius + 1e-9
    assert r.min() >= r_min - 1e-9
    assert (r < radius - 1e-6).sum() > 100  # points on chords between columns exist
    # every plane seen by all columns gets a point in every column
    z_bottom, z_top = np.nanmax(xyz[:, 0, 2]), np.nanmin(xyz[:, -1, 2])
    for k in range(math.ceil(z_bottom / H) + 1, math.floor(z_top / H)):
        assert np.unique(s.column[s.plane == k]).size == cols
    # nothing outside the scanned heights
    assert s.plane.min() * H > np.nanmin(xyz[..., 2])
    assert s.plane.max() * H <= np.nanmax(xyz[..., 2])


def test_tilted_plane_sections_lie_on_the_plane() -> None:
    # linear interpolation on a planar wall is exact: catches a wrong interpolation parameter
    rng = np.random.default_rng(5)
    u = np.linspace(-2.0, 2.0, 23)[:, None] + 0.02 * rng.standard_normal((23, 19))
    v = np.linspace(-1.5, 1.5, 19)[None, :] + 0.02 * rng.standard_normal((23, 19))
    origin = np.array([4.0, 1.0, 37.0])
    e_u = np.array([0.0, 1.0, 0.3])
    e_v = np.array([0.5, 0.2, 1.0])
    xyz = origin + u[..., None] * e_u + v[..., None] * e_v
    normal = np.cross(e_u, e_v)
    normal /= np.linalg.norm(normal)
    s = slice_grid(xyz)
    assert len(s) > 500
    assert np.abs((s.xyz - origin) @ normal).max() < 1e-9
    assert np.array_equal(s.xyz[:, 2], s.plane * H)


def _ray_to_sphere(o: np.ndarray, d: np.ndarray, c: np.ndarray, rho: float) -> np.ndarray:
    """Distance along unit rays d from o to the sphere (c, rho), inf when missed."""
    oc = o - c
    b = (d * oc).sum(-1)
    disc = b * b - (oc @ oc - rho**2)
    t = -b - np.sqrt(np.where(disc >= 0, disc, np.nan))
    return np.where((disc >= 0) & (t > 0), t, np.inf)


def test_occluder_gives_no_points_between_it_and_the_wall() -> None:
    radius, rho = 6.0, 0.6
    cols, rows = 240, 120
    o = np.array([0.3, 0.2, 110.0])
    centre = np.array([2.5, 0.5, 110.2])
    az = (np.arange(cols) * (2 * np.pi / cols))[:, None]
    el = np.linspace(-0.8, 0.8, rows)[None, :]
    d = np.stack(np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az),
                                     np.sin(el)), axis=-1)
    t_wall = _ray_to_cylinder(o[0], o[1], az, radius) / np.cos(el)
    t_ball = _ray_to_sphere(o, d, centre, rho)
    assert np.isfinite(t_ball).sum() > 100  # the ball hides part of the wall
    xyz = o + np.minimum(t_wall, t_ball)[..., None] * d

    on_wall = ~np.isfinite(t_ball)
    wall = np.where(on_wall[..., None], xyz, np.nan)
    horiz = np.hypot(*(wall[1:, :, :2] - wall[:-1, :, :2]).transpose(2, 0, 1))
    r_min = math.sqrt(radius**2 - np.nanmax(horiz) ** 2 / 4) - 1e-9

    def stray(s: Sections) -> np.ndarray:
        # points on the ball's chords are inside the ball; on the wall's chords, r >= r_min
        in_ball = np.linalg.norm(s.xyz - centre, axis=1) <= rho + 1e-9
        on_wall = np.hypot(s.xyz[:, 0], s.xyz[:, 1]) >= r_min
        return ~(in_ball | on_wall)

    s = slice_grid(xyz)
    assert len(s) > 10000
    assert not stray(s).any()
    assert (np.linalg.norm(s.xyz - centre, axis=1) <= rho + 1e-9).sum() > 50  # ball is sliced
    # without the jump rule the silhouette edges leave points in the gap
    assert stray(slice_grid(xyz, jump_factor=np.inf)).sum() > 20


def test_missing_points_create_no_points() -> None:
    # scanner on the axis: rows have one height, so only vertical edges cross planes
    xyz = _cylinder_scan(40, 30, 5.0, (0.0, 0.0, 3.0), (-0.6, 0.6))
    full = slice_grid(xyz)
    holed = xyz.copy()
    holed[5, 10:15] = np.nan
    holed[9, 20, 1] = np.nan  # one coordinate is enough
    s = slice_grid(holed)
    for c in range(40):
        got = s.xyz[s.column == c]
        ref = full.xyz[full.column == c]
        if c == 5:  # edges (5, 9)-(5, 10) ... (5, 14)-(5, 15) are gone
            z = ref[:, 2]
            ref = ref[(z <= xyz[5, 9, 2]) | (z > xyz[5, 15, 2])]
        elif c == 9:
            z = ref[:, 2]
            ref = ref[(z <= xyz[9, 19, 2]) | (z > xyz[9, 21, 2])]
        assert np.array_equal(got, ref)
    assert len(s) < len(full)
    assert len(slice_grid(np.full((6, 5, 3), np.nan))) == 0


def test_last_and_first_column_are_not_joined() -> None:
    # a 360-degree row of 4 points: only edge (2, 3) crosses planes, the wrap (3, 0) would too
    az = np.arange(4) * (np.pi / 2)
    z = np.array([0.01, 0.02, 0.03, 0.12])
    xyz = np.stack([np.cos(az), np.sin(az), z], axis=-1)[:, None, :]
    s = slice_grid(xyz)
    assert s.plane.tolist() == [1, 2]
    assert s.column.tolist() == [2, 2]


# --------------------------------------------------------------------------------------------
# planes and the jump rule, by hand


def _column(z: list[float], x: list[float] | None = None) -> np.ndarray:
    """One column (vertical edges only) with the given heights."""
    n = len(z)
    x = [0.0] * n if x is None else x
    return np.array([[x[i], 0.0, z[i]] for i in range(n)])[None, :, :]


def test_edge_crossing_several_planes() -> None:
    xyz = np.array([[[0.0, 0.0, 0.01], [1.1, 2.2, 0.23]]])
    s = slice_grid(xyz)
    assert s.plane.tolist() == [1, 2, 3, 4]
    assert np.array_equal(s.xyz[:, 2], np.array([1, 2, 3, 4]) * H)
    t = (np.array([0.05, 0.10, 0.15, 0.20]) - 0.01) / 0.22
    assert np.allclose(s.xyz[:, 0], 1.1 * t, rtol=0, atol=1e-12)
    assert np.allclose(s.xyz[:, 1], 2.2 * t, rtol=0, atol=1e-12)
    # downwards: the same planes, still ascending, interpolated from the first endpoint
    down = slice_grid(xyz[:, ::-1].copy())
    assert down.plane.tolist() == [1, 2, 3, 4]
    assert np.allclose(down.xyz, s.xyz, rtol=0, atol=1e-12)


def test_vertex_on_a_plane_is_counted_once() -> None:
    for z in ([0.01, 2 * H, 0.17], [0.17, 2 * H, 0.01]):
        s = slice_grid(_column(z, x=[0.0, 0.001, 0.002]))
        assert sorted(s.plane.tolist()) == [1, 2, 3]
    # horizontal edges too, and both endpoints on planes
    row = np.array([[[0.0, 0.0, 1 * H]], [[0.01, 0.0, 2 * H]], [[0.02, 0.0, 3 * H]]])
    s = slice_grid(row)
    assert s.plane.tolist() == [2, 3]
    assert s.column.tolist() == [0, 1]
    # an edge lying in a plane crosses nothing
    assert len(slice_grid(_column([2 * H, 2 * H]))) == 0


def test_negative_and_large_heights() -> None:
    s = slice_grid(_column([-0.12, -0.01]))
    assert s.plane.tolist() == [-2, -1]
    assert np.array_equal(s.xyz[:, 2], np.array([-2, -1]) * H)
    s = slice_grid(_column([400.01, 400.13]))
    assert s.plane.tolist() == [8001, 8002]
    assert np.array_equal(s.xyz[:, 2], np.array([8001.0, 8002.0]) * H)
    # heights exactly on and one ulp around planes near 400 m
    k = np.arange(8000, 8006)
    on = k * H
    z = np.sort(np.concatenate([on, np.nextafter(on, np.inf), np.nextafter(on, -np.inf)]))
    s = slice_grid(_column(list(z), x=list(np.arange(z.size) * 1e-3)))
    assert s.plane.tolist() == list(range(8000, 8006))  # each plane exactly once
    ref = slice_grid_naive(_column(list(z), x=list(np.arange(z.size) * 1e-3)), H, 4.0)
    assert np.array_equal(s.plane, ref[1])
    assert np.array_equal(s.xyz, ref[0])


def test_height_too_far_from_zero_raises(numba_threads: int) -> None:
    with pytest.raises(ValueError, match="column 0"):
        slice_grid(_column([1e15, 1e15 + 1.0]))
    g = _wall_grid(np.random.default_rng(1), cols=9, rows=5)
    g[6, 2, 2] = 1e15  # column 6's point: found in column 5's pass (its right neighbour)
    with pytest.raises(ValueError, match="column 5 or 6"):
        slice_grid(g)


@pytest.mark.parametrize("transpose", [False, True])
def test_jump_rule_by_hand(transpose: bool) -> None:
    def run(z: list[float], f: float = 4.0) -> Sections:
        g = _column(z)
        return slice_grid(g.transpose(1, 0, 2).copy() if transpose else g, jump_factor=f)

    # one long edge between short ones: a jump
    assert len(run([0.0, 0.01, 0.02, 0.5, 0.51, 0.52])) == 0
    assert len(run([0.0, 0.01, 0.02, 0.5, 0.51, 0.52], f=np.inf)) == 10
    # all edges long (grazing incidence): kept
    assert len(run([0.0, 0.3, 0.6, 0.9])) == 18
    # no neighbour: kept; a missing neighbour is ignored
    assert len(run([0.0, 1.0])) == 20
    assert len(run([np.nan, 0.0, 0.5, np.nan])) == 10
    assert len(run([np.nan, 0.0, 0.5, 0.51])) == 0
    # exactly jump_factor times the shorter neighbour is kept, a little more is not
    # (the outer edges cross 3 + 5 planes and are kept: their only neighbour is long)
    assert len(run([-0.125, 0.0, 0.5, 0.75])) == 3 + 10 + 5
    assert len(run([-0.125, 0.0, 0.5000001, 0.75])) == 3 + 5


# --------------------------------------------------------------------------------------------
# sort_by_plane and validation


def test_sort_by_plane() -> None:
    s = slice_grid(_wall_grid(np.random.default_rng(2), cols=21, rows=15))
    srt, counts, k_min = sort_by_plane(s)
    order = np.argsort(s.plane, kind="stable")
    assert np.array_equal(srt.plane, s.plane[order])
    assert np.array_equal(srt.xyz, s.xyz[order])
    assert np.array_equal(srt.column, s.column[order])
    assert k_min == s.plane.min()
    assert counts.dtype == np.int64
    assert counts.size == s.plane.max() - k_min + 1
    assert np.array_equal(counts, np.bincount(s.plane - k_min))
    empty, c, k = sort_by_plane(Sections.empty())
    assert len(empty) == 0
    assert c.size == 0
    assert k == 0


def test_sort_offsets_by_plane() -> None:
    """The offsets are sort_by_plane's points minus the origin in float64, rounded once."""
    rng = np.random.default_rng(4)
    s = slice_grid(_wall_grid(rng, cols=23, rows=19) + np.array([512.3, -77.25, 3.0]))
    srt, counts, k_min = sort_by_plane(s)
    origin = (512.0, -77.0, 0.5)
    off, c2, k2 = sort_offsets_by_plane(s, origin)
    assert off.dtype == np.float32 and off.shape == (len(s), 3)
    assert np.array_equal(off, (srt.xyz - np.array(origin)).astype(np.float32))
    assert np.array_equal(c2, counts) and k2 == k_min
    # the stored offset is within float32's rounding of the world point
    assert np.abs(off.astype(np.float64) + origin - srt.xyz).max() < 1e-6
    e, c, k = sort_offsets_by_plane(Sections.empty(), origin)
    assert e.shape == (0, 3) and e.dtype == np.float32 and c.size == 0 and k == 0
    with pytest.raises(ValueError, match="origin"):
        sort_offsets_by_plane(s, (0.0, 0.0))


def test_validation() -> None:
    g = np.zeros((4, 3, 3))
    with pytest.raises(ValueError, match="shape"):
        slice_grid(np.zeros((4, 3)))
    with pytest.raises(ValueError, match="shape"):
        slice_grid(np.zeros((4, 3, 4)))
    with pytest.raises(TypeError, match="floats"):
        slice_grid(np.zeros((4, 3, 3), dtype=np.int32))
    for h in (0.0, -0.05, np.nan, np.inf):
        with pytest.raises(ValueError, match="interval_m"):
            slice_grid(g, interval_m=h)
    for f in (0.0, -1.0, np.nan):
        with pytest.raises(ValueError, match="jump_factor"):
            slice_grid(g, jump_factor=f)
    with pytest.raises(ValueError, match="need grid columns"):
        slice_grid(g[2:4], owned=(2, 4), block_start=2, total_columns=4)  # no left halo
    with pytest.raises(ValueError, match="need grid columns"):
        slice_grid(g[0:2], owned=(0, 2), block_start=0, total_columns=4)  # no right halo
    with pytest.raises(ValueError, match="does not fit"):
        slice_grid(g, block_start=2, total_columns=5)
    with pytest.raises(ValueError, match="not inside"):
        slice_grid(g, owned=(0, 5))
    assert len(slice_grid(g, owned=(2, 2))) == 0
    assert len(slice_grid(np.zeros((4, 0, 3)))) == 0
    # float32 is accepted (converted exactly)
    w = _wall_grid(np.random.default_rng(0)).astype(np.float32)
    _assert_same(slice_grid(w), slice_grid(w.astype(np.float64)))


def test_one_pass_outputs_grow_past_their_first_size() -> None:
    """The one-pass kernel started with room for one row gives the two-pass result."""
    from furnace_wall.tasks.slicing import _slice_sequential

    xyz = _wall_grid(np.random.default_rng(9), cols=30, rows=21)
    ref = slice_grid_naive(xyz, H, 4.0)
    out_xyz, plane, column, n, bad = _slice_sequential(xyz, 0, 0, 30, 30, H, 1.0 / H, 16.0, 1,
                                                       np.zeros(3))
    assert bad == -1 and n == ref[1].size > 100
    assert out_xyz.shape[0] >= n
    assert np.array_equal(out_xyz[:n], ref[0])
    assert np.array_equal(plane[:n], ref[1])
    assert np.array_equal(column[:n], ref[2])


@pytest.mark.parametrize("numba_threads", [1, 2], indirect=True)
def test_offsets_from_an_origin_slice_as_their_world_points(numba_threads: int) -> None:
    """float32 offsets with their origin (how the store keeps points) give the sections of the
    world points they make, ``origin + float64(offset)``, bit for bit: whole, and as tiles."""
    rng = np.random.default_rng(12)
    origin = (637012.24, 849028.31, 431.66)
    world = _wall_grid(rng, cols=40, rows=33) + np.array(origin)
    offsets = (world - np.array(origin)).astype(np.float32)
    made = np.array(origin) + offsets.astype(np.float64)
    assert not np.array_equal(made, world, equal_nan=True)  # the float32 rounding shows
    _assert_same(slice_grid(offsets, origin=origin), slice_grid(made))
    for c0, c1 in [(0, 7), (7, 30), (30, 40)]:
        lo, hi = tile_block_range(c0, c1, 40)
        _assert_same(slice_grid(offsets[lo:hi], owned=(c0, c1), block_start=lo, total_columns=40,
                                origin=origin),
                     slice_grid(made[lo:hi], owned=(c0, c1), block_start=lo, total_columns=40))
    with pytest.raises(ValueError, match="origin must be finite"):
        slice_grid(offsets, origin=(np.nan, 0.0, 0.0))
