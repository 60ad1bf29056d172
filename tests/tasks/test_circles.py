"""Tests of furnace_wall.tasks.circles: per-plane RANSAC circle fits of section points."""

from __future__ import annotations

import math

import numpy as np
import pytest

from furnace_wall.tasks import circles
from furnace_wall.tasks.circles import CircleFits, fit_circles

_M64 = (1 << 64) - 1
_GOLDEN = 0x9E3779B97F4A7C15


def wall_plane(rng: np.random.Generator, n: int, cx: float, cy: float, r: float, *,
               noise_m: float = 0.003, junk: float = 0.3, inner: float = 0.15) -> np.ndarray:
    """n section points: a wall circle with noise, ``junk`` uniform outliers over the bounding
    square and an ``inner`` fraction on a small inner structure (a 0.4 m pipe)."""
    nj, ni = int(junk * n), int(inner * n)
    nw = n - nj - ni
    t = rng.uniform(0, 2 * np.pi, nw)
    rr = r + rng.normal(0, noise_m, nw)
    wall = np.c_[cx + rr * np.cos(t), cy + rr * np.sin(t)]
    box = np.c_[rng.uniform(cx - 1.1 * r, cx + 1.1 * r, nj),
                rng.uniform(cy - 1.1 * r, cy + 1.1 * r, nj)]
    t = rng.uniform(0, 2 * np.pi, ni)
    pipe = np.c_[cx + 0.4 * r + 0.4 * np.cos(t), cy - 0.2 * r + 0.4 * np.sin(t)]
    pipe += rng.normal(0, noise_m, pipe.shape)
    pts = np.r_[wall, box, pipe]
    return pts[rng.permutation(n)]


def planes(seed: int, count: int, n: int = 2000, **kw) -> tuple[np.ndarray, np.ndarray,
                                                                np.ndarray]:
    rng = np.random.default_rng(seed)
    truth = np.c_[rng.uniform(-500, 500, count), rng.uniform(-500, 500, count),
                  rng.uniform(3.0, 8.0, count)]
    pts = [wall_plane(rng, n, *t, **kw) for t in truth]
    offsets = np.concatenate([[0], np.cumsum([len(p) for p in pts])]).astype(np.int64)
    return np.concatenate(pts), offsets, truth


def test_known_circles_with_outliers() -> None:
    xy, offsets, truth = planes(1, 10)
    fits = fit_circles(xy, offsets, np.arange(10) * 0.05)
    assert isinstance(fits, CircleFits)
    assert fits.ok.all()
    np.testing.assert_array_equal(fits.plane, np.arange(10))
    np.testing.assert_allclose(fits.center, truth[:, :2], atol=0.002)
    np.testing.assert_allclose(fits.radius_m, truth[:, 2], atol=0.002)
    # the wall (55 %) plus the junk points inside the 10 cm band: 600 of them over a square of
    # side 2.2 r, of which the band's area 2 pi r 0.2 m holds 26 % / r (+ 6 sigma)
    assert np.all(fits.inliers >= 1100)
    assert np.all(fits.inliers <= 1100 + 600 * 0.26 / truth[:, 2] + 45)


def test_xyz_and_subrange_offsets() -> None:
    xy, offsets, truth = planes(2, 6, n=777)
    xyz = np.c_[xy, np.full(len(xy), 12.5)]
    a = fit_circles(xy, offsets, np.zeros(6))
    b = fit_circles(xyz, offsets, np.zeros(6))
    for name in ("center", "radius_m", "inliers", "ok"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    # planes 2..5 of the big array, addressed by their offsets (not starting at 0)
    c = fit_circles(xy, offsets[2:7], np.zeros(4), plane_ids=np.arange(2, 6))
    np.testing.assert_array_equal(c.center, a.center[2:6])
    np.testing.assert_array_equal(c.plane, [2, 3, 4, 5])


def test_grouping_and_order_do_not_change_results() -> None:
    xy, offsets, _ = planes(3, 10, n=1500)
    z = np.arange(10) * 0.05
    together = fit_circles(xy, offsets, z, seed=11)
    for i in range(10):
        one = fit_circles(xy[offsets[i]:offsets[i + 1]], offsets[i:i + 2] - offsets[i],
                          z[i:i + 1], seed=11, plane_ids=np.array([i]))
        assert one.plane[0] == i
        np.testing.assert_array_equal(one.center[0], together.center[i])
        assert one.radius_m[0] == together.radius_m[i]
        assert one.inliers[0] == together.inliers[i]
    # reversed order, each plane keeping its id
    parts = [xy[offsets[i]:offsets[i + 1]] for i in range(10)][::-1]
    rev_off = np.concatenate([[0], np.cumsum([len(p) for p in parts])])
    rev = fit_circles(np.concatenate(parts), rev_off, z[::-1], seed=11,
                      plane_ids=np.arange(10)[::-1])
    np.testing.assert_array_equal(rev.center[::-1], together.center)
    np.testing.assert_array_equal(rev.inliers[::-1], together.inliers)


def test_seed_changes_samples_not_the_answer() -> None:
    xy, offsets, truth = planes(4, 3)
    a = fit_circles(xy, offsets, np.zeros(3), seed=0)
    b = fit_circles(xy, offsets, np.zeros(3), seed=12345)
    np.testing.assert_allclose(a.radius_m, b.radius_m, atol=1e-3)
    np.testing.assert_allclose(b.radius_m, truth[:, 2], atol=0.002)


def test_bad_planes_are_flagged() -> None:
    rng = np.random.default_rng(5)
    good = wall_plane(rng, 1000, 1.0, 2.0, 5.0)
    few = wall_plane(rng, 40, 1.0, 2.0, 5.0, junk=0.0, inner=0.0)  # < min_inliers
    junk = rng.uniform(-6, 6, (3000, 2))  # no wall: inliers far below 30 %
    two = good[:2]
    parts = [good, few, junk, np.empty((0, 2)), two]
    offsets = np.concatenate([[0], np.cumsum([len(p) for p in parts])])
    fits = fit_circles(np.concatenate(parts), offsets, np.arange(5.0))
    np.testing.assert_array_equal(fits.ok, [True, False, False, False, False])
    assert fits.inliers[1] == 40  # fitted, just too few
    assert fits.inliers[2] < 0.3 * 3000
    assert np.isnan(fits.radius_m[3])
    assert fits.inliers[3] == 0
    assert np.isnan(fits.radius_m[4])
    assert fits.inliers[4] == 0
    assert fits.radius_m[0] == pytest.approx(5.0, abs=0.002)


def test_validation() -> None:
    xy, offsets, _ = planes(6, 2, n=100)
    with pytest.raises(ValueError, match="z_m"):
        fit_circles(xy, offsets, np.zeros(3))
    with pytest.raises(ValueError, match="offsets"):
        fit_circles(xy, offsets[::-1].copy(), np.zeros(2))
    with pytest.raises(ValueError, match="offsets"):
        fit_circles(xy, offsets.astype(float), np.zeros(2))
    with pytest.raises(ValueError, match="xy"):
        fit_circles(xy[:, :1], offsets, np.zeros(2))
    with pytest.raises(ValueError, match="band_m"):
        fit_circles(xy, offsets, np.zeros(2), band_m=0.0)
    with pytest.raises(ValueError, match="plane_ids"):
        fit_circles(xy, offsets, np.zeros(2), plane_ids=np.array([1]))


# ---- the kernel against a naive Python version -------------------------------------------------


def _splitmix(state: int) -> tuple[int, int]:
    state = (state + _GOLDEN) & _M64
    z = state
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _M64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _M64
    return state, z ^ (z >> 31)


def _inside(x: np.ndarray, y: np.ndarray, c: tuple[float, float, float],
            band: float) -> np.ndarray:
    cx, cy, r = c
    d2 = (x - cx) ** 2 + (y - cy) ** 2
    return (d2 >= max(r - band, 0.0) ** 2) & (d2 <= (r + band) ** 2)


def _naive_kasa(x: np.ndarray, y: np.ndarray) -> tuple[float, float, float]:
    mx, my = x.mean(), y.mean()
    u, v = x - mx, y - my
    a = np.stack([u, v, np.ones_like(u)], axis=1)
    d, e, f = np.linalg.lstsq(a, -(u * u + v * v), rcond=None)[0]
    return mx - d / 2, my - e / 2, float(np.sqrt(d * d / 4 + e * e / 4 - f))


def _naive_geometric(x: np.ndarray, y: np.ndarray,
                     c: tuple[float, float, float]) -> tuple[float, float, float]:
    p = np.array(c, dtype=float)
    for _ in range(30):
        dx, dy = x - p[0], y - p[1]
        d = np.hypot(dx, dy)
        jac = np.stack([-dx / d, -dy / d, -np.ones_like(d)], axis=1)
        step = np.linalg.solve(jac.T @ jac, -jac.T @ (d - p[2]))
        p += step
        if np.abs(step).sum() <= 1e-10 * (abs(p[2]) + 1):
            break
    return float(p[0]), float(p[1]), float(p[2])


def naive_fit_plane(x: np.ndarray, y: np.ndarray, plane_id: int, seed: int, band: float,
                    iterations: int, cap: int) -> tuple[float, float, float, int]:
    """The kernel's algorithm in plain Python (x, y already relative to the plane mean)."""
    n = len(x)
    m = min(n, cap)
    sub = np.array([(j * n) // m for j in range(m)])
    sx, sy = x[sub], y[sub]
    _, a = _splitmix(seed)
    state = a ^ ((plane_id * _GOLDEN) & _M64)
    best, best_c = -1, None
    need, it = iterations, 0
    while it < need:
        it += 1
        idx = []
        for _ in range(3):
            state, v = _splitmix(state)
            idx.append(v % m)
        i0, i1, i2 = idx
        if len({i0, i1, i2}) < 3:
            continue
        ax, ay = sx[i1] - sx[i0], sy[i1] - sy[i0]
        bx, by = sx[i2] - sx[i0], sy[i2] - sy[i0]
        a2, b2 = ax * ax + ay * ay, bx * bx + by * by
        d = 2 * (ax * by - ay * bx)
        if not abs(d) > 1e-12 * (a2 + b2):
            continue
        ux, uy = (by * a2 - ay * b2) / d, (ax * b2 - bx * a2) / d
        c = (sx[i0] + ux, sy[i0] + uy, float(np.hypot(ux, uy)))
        count = int(_inside(sx, sy, c, band).sum())
        if count > best:
            best, best_c = count, c
            # enough hypotheses to have drawn three inliers with probability 1 - 1e-6
            w3 = (best / m) ** 3
            need = 32 if w3 >= 1 else math.ceil(math.log(1e-6) / math.log(1 - w3))
            need = min(max(need, 32), iterations)
    sel = _inside(x, y, best_c, band)
    c = _naive_kasa(x[sel], y[sel])
    sel = _inside(x, y, c, band)
    count = int(sel.sum())
    for _ in range(6):
        c = _naive_geometric(x[sel], y[sel], c)
        sel = _inside(x, y, c, band)
        if sel.sum() == count:
            break
        count = int(sel.sum())
    return c[0], c[1], c[2], count


@pytest.mark.parametrize(("n", "cap", "iterations"),
                         [(301, 97, 40), (150, 4096, 25), (3000, 1024, 256)])
def test_kernel_matches_naive(n: int, cap: int, iterations: int) -> None:
    rng = np.random.default_rng(8)
    pts = [wall_plane(rng, n, 3.0, -2.0, 4.0), wall_plane(rng, n + 13, 0.5, 0.2, 2.5)]
    xy = np.concatenate(pts)
    offsets = np.array([0, n, 2 * n + 13])
    ids = np.array([17, 4])
    fits = fit_circles(xy, offsets, np.zeros(2), iterations=iterations, sample_cap=cap,
                       seed=99, plane_ids=ids, sector_window_m=0.0)
    for k, p in enumerate(pts):
        mean = p.mean(axis=0)
        cx, cy, r, count = naive_fit_plane(p[:, 0] - mean[0], p[:, 1] - mean[1], int(ids[k]),
                                           99, 0.10, iterations, cap)
        assert fits.inliers[k] == count
        np.testing.assert_allclose(fits.center[k], [cx + mean[0], cy + mean[1]], atol=1e-9)
        assert fits.radius_m[k] == pytest.approx(r, abs=1e-9)


def test_splitmix_matches_reference() -> None:
    state = 12345
    got = []
    s = np.uint64(12345)
    for _ in range(5):
        s, v = circles._splitmix64(np.uint64(s))  # numba returns Python ints
        got.append(int(v))
    want = []
    for _ in range(5):
        state, v = _splitmix(state)
        want.append(v)
    assert got == want


def test_sector_refinement_centres_a_strongly_distorted_section() -> None:
    """A section distorted by 0.4 m (n = 2 waves, far beyond the 10 cm band) plus an inner
    pipe: the band's inliers are partial arcs, the sector step finds the true centre."""
    rng = np.random.default_rng(5)
    t = rng.uniform(0, 2 * np.pi, 6000)
    r = 1.6 + 0.4 * np.sin(2 * t + 0.3) + rng.normal(0, 0.003, t.size)
    wall = np.column_stack([12.0 + r * np.cos(t), -7.0 + r * np.sin(t)])
    pipe_t = rng.uniform(0, 2 * np.pi, 400)
    pipe = np.column_stack([12.0 + 1.0 + 0.1 * np.cos(pipe_t), -7.0 + 0.1 * np.sin(pipe_t)])
    xy = np.concatenate([wall, pipe])
    offsets = np.array([0, xy.shape[0]])
    plain = fit_circles(xy, offsets, np.zeros(1), sector_window_m=0.0)
    refined = fit_circles(xy, offsets, np.zeros(1))
    err_plain = np.hypot(*(plain.center[0] - [12.0, -7.0]))
    err = np.hypot(*(refined.center[0] - [12.0, -7.0]))
    assert err < 0.01
    assert err_plain > 5 * err  # without the step the centre leans towards the arcs
    assert refined.radius_m[0] == pytest.approx(1.6, abs=0.03)


def test_sector_of_a_direction_is_the_atan2_sector():
    from furnace_wall.tasks.circles import _SECTOR_TANS, _SECTORS, _sector_of

    rng = np.random.default_rng(7)
    width = 2.0 * np.pi / _SECTORS
    # random directions, and directions a micro-radian either side of every sector border
    borders = np.arange(_SECTORS) * width - np.pi
    ang = np.concatenate([rng.uniform(-np.pi, np.pi, 20_000), borders + 1e-6, borders - 1e-6])
    scale = rng.uniform(1e-3, 50.0, ang.size)
    dx, dy = scale * np.cos(ang), scale * np.sin(ang)
    got = np.array([_sector_of(a, b, _SECTOR_TANS) for a, b in zip(dx, dy, strict=True)])
    want = np.minimum(((np.arctan2(dy, dx) + np.pi) / width).astype(np.int64), _SECTORS - 1)
    assert np.array_equal(got, want)


def _point_by_point_geometric(x: np.ndarray, y: np.ndarray, cx: float, cy: float,
                               r: float) -> tuple[float, float, float, bool]:
    """Gauss-Newton on the distances to the circle, one point at a time in plain Python (a
    point at the centre skipped), with the kernel's solver and stopping rule."""
    n = x.size
    for _ in range(circles._GN_ITERATIONS):
        a = [0.0] * 8
        for j in range(n):
            dx, dy = float(x[j]) - cx, float(y[j]) - cy
            dd = math.sqrt(dx * dx + dy * dy)
            if dd == 0.0:
                continue
            jx, jy, res = -dx / dd, -dy / dd, dd - r
            a[0] += jx * jx
            a[1] += jx * jy
            a[2] -= jx
            a[3] += jy * jy
            a[4] -= jy
            a[5] -= jx * res
            a[6] -= jy * res
            a[7] += res
        d = circles._solve3(a[0], a[1], a[2], a[3], a[4], float(n), a[5], a[6], a[7])
        if not d[3]:
            return cx, cy, r, False
        cx, cy, r = cx + d[0], cy + d[1], r + d[2]
        if abs(d[0]) + abs(d[1]) + abs(d[2]) <= 1e-10 * (abs(r) + 1.0):
            break
    return cx, cy, r, r > 0.0


def test_geometric_fit_is_the_point_by_point_gauss_newton():
    """The geometric fit (a vectorised pass for the points' terms, then the sums in point
    order) gives bit for bit the circle of a plain point-by-point Gauss-Newton, also with a
    point exactly at the starting centre (it adds nothing)."""
    rng = np.random.default_rng(3)
    xy = wall_plane(rng, 3001, 0.4, -0.2, 5.0, junk=0.0, inner=0.0)
    x = np.ascontiguousarray(xy[:, 0])
    y = np.ascontiguousarray(xy[:, 1])
    start = (0.3, -0.1, 4.9)
    x[17], y[17] = start[0], start[1]
    scratch = [np.empty(x.size) for _ in range(3)]
    got = circles._geometric(x, y, *start, *scratch)
    want = _point_by_point_geometric(x, y, *start)
    assert got == want
    assert got[3] and abs(got[2] - 5.0) < 0.01
