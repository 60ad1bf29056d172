"""Tests of furnace_wall.tasks.segments: R(z) profiles split into cylinders, cones and tori."""

from __future__ import annotations

import numpy as np
import pytest

from furnace_wall.tasks import segment_breaks as breaks
from furnace_wall.tasks import segment_fits as fits
from furnace_wall.tasks.profile import Segment, profile_radius
from furnace_wall.tasks.segments import segment_profile

FURNACE_TYPES = ["cylinder", "cone", "cylinder", "torus"]


def furnace_borders(scale: float) -> np.ndarray:
    """z of the borders of the simulator's `furnace` profile (paper Table 1), bottom to top."""
    return np.concatenate([[0.0], np.cumsum(np.array([7.2, 1.1, 13.75, 0.85]) * scale)])


def furnace_radius(z: np.ndarray, scale: float, tube: float = 1.0) -> np.ndarray:
    """True R(z): cylinder 5.8, cone to 6.4, cylinder 6.4, fillet tangent to it curving in."""
    b = furnace_borders(scale)
    r1, r3, a = 5.8 * scale, 6.4 * scale, tube * scale
    out = np.full(z.shape, r1)
    cone = (z >= b[1]) & (z < b[2])
    out[cone] = r1 + (r3 - r1) * (z[cone] - b[1]) / (b[2] - b[1])
    out[(z >= b[2]) & (z < b[3])] = r3
    top = z >= b[3]
    u = np.minimum(z[top] - b[3], a)
    out[top] = r3 - a + np.sqrt(a * a - u * u)
    return out


def furnace_profile(scale: float, seed: int, *, interval_m: float = 0.05,
                    noise_m: float = 0.005, top_noise_m: float = 0.01,
                    distortion_m: float = 0.03, bump_m: float = 0.10,
                    missing: float = 0.1, spikes: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Per-plane radii of the furnace profile as the pipeline would see them.

    Planes every ``interval_m`` (not scaled); noise on the radii, heavier (and twice as many
    missing planes) in the top 3 m x scale; a smooth distortion (wavelength 6.6 m x scale); a
    raised-cosine scaffolding bump ``bump_m`` deep over 1 m (x scale) inside the long cylinder;
    a run of 0.4 m x scale of missing planes in the first cylinder; a few wild radii."""
    rng = np.random.default_rng(seed)
    b = furnace_borders(scale)
    z = np.arange(0.0, b[-1] + 1e-9, interval_m)
    r = furnace_radius(z, scale)
    r += distortion_m * scale * np.sin(2 * np.pi * z / (6.6 * scale) + rng.uniform(0, 2 * np.pi))
    zb, wb = b[2] + 0.4 * (b[3] - b[2]), 1.0 * scale
    near = np.abs(z - zb) < wb / 2
    r[near] -= bump_m * scale * 0.5 * (1 + np.cos(2 * np.pi * (z[near] - zb) / wb))
    top = z > b[-1] - 3.0 * scale
    r += rng.normal(0.0, 1.0, z.size) * np.where(top, top_noise_m, noise_m)
    keep = rng.random(z.size) >= np.where(top, 2 * missing, missing)
    g0 = 0.3 * b[1]
    keep &= ~((z > g0) & (z < g0 + 0.4 * scale))
    wild = rng.choice(np.flatnonzero(keep & (z < b[-1] - 0.5 * scale)), spikes, replace=False)
    r[wild] += rng.choice([-1, 1], spikes) * rng.uniform(0.3, 1.0, spikes) * scale
    return z[keep], r[keep]


def assert_contiguous(segs: list[Segment], z: np.ndarray) -> None:
    assert segs[0].z_min == pytest.approx(np.nanmin(z))
    assert segs[-1].z_max == pytest.approx(np.nanmax(z))
    for lower, upper in zip(segs[:-1], segs[1:], strict=True):
        assert lower.z_max == upper.z_min
        assert lower.z_max > lower.z_min


# ---- the furnace profile ---------------------------------------------------------------------


@pytest.mark.parametrize(("scale", "top_noise_m"), [(1.0, 0.01), (0.5, 0.0075)])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_furnace_profile_types_and_borders(scale: float, top_noise_m: float, seed: int) -> None:
    z, r = furnace_profile(scale, seed, top_noise_m=top_noise_m)
    segs = segment_profile(z, r)
    assert [s.type for s in segs] == FURNACE_TYPES
    assert_contiguous(segs, z)
    truth = furnace_borders(scale)
    found = np.array([s.z_min for s in segs[1:]])
    np.testing.assert_allclose(found, truth[1:4], atol=0.10)
    # initial parameters: the distortion (3 cm x scale) averages out over the cylinders
    assert segs[0].params["radius"] == pytest.approx(5.8 * scale, abs=0.015)
    assert segs[2].params["radius"] == pytest.approx(6.4 * scale, abs=0.015)
    assert segs[1].params["radius_bottom"] == pytest.approx(5.8 * scale, abs=0.04)
    assert segs[1].params["radius_top"] == pytest.approx(6.4 * scale, abs=0.04)
    torus = segs[3].params
    assert torus["sign"] == 1.0
    assert torus["tube_radius"] == pytest.approx(1.0 * scale, rel=0.25)
    # tangent to the cylinder below: the centre at the torus's bottom, the tube inside the wall
    assert torus["center_z"] == pytest.approx(segs[3].z_min, abs=0.06)
    assert torus["center_r"] + torus["tube_radius"] == pytest.approx(6.4 * scale, abs=0.03)


def test_furnace_profile_follows_the_data() -> None:
    """The segments' R(z) stays within a few cm of the true profile everywhere (scale 1)."""
    z, r = furnace_profile(1.0, 3)
    segs = segment_profile(z, r)
    zz = np.linspace(0.0, furnace_borders(1.0)[-1], 2000)
    model, _ = profile_radius(segs, zz)
    err = np.abs(model - furnace_radius(zz, 1.0))
    assert np.percentile(err, 99) < 0.05
    assert np.median(err) < 0.02


def test_clean_furnace_profile_is_exact() -> None:
    z = np.arange(0.0, furnace_borders(1.0)[-1] + 1e-9, 0.05)
    segs = segment_profile(z, furnace_radius(z, 1.0))
    assert [s.type for s in segs] == FURNACE_TYPES
    np.testing.assert_allclose([s.z_min for s in segs[1:]], [7.2, 8.3, 22.05], atol=0.01)
    assert segs[0].params["radius"] == pytest.approx(5.8, abs=1e-6)
    assert segs[3].params["tube_radius"] == pytest.approx(1.0, abs=0.01)
    assert segs[3].params["center_r"] == pytest.approx(5.4, abs=0.01)


def test_mirrored_profile_has_the_torus_at_the_bottom() -> None:
    z, r = furnace_profile(1.0, 4, bump_m=0.0, spikes=0)
    segs = segment_profile(-z, r)
    assert [s.type for s in segs] == FURNACE_TYPES[::-1]
    np.testing.assert_allclose([s.z_max for s in segs[:3]], [-22.05, -8.3, -7.2], atol=0.10)
    assert segs[0].params["center_z"] == pytest.approx(segs[0].z_max, abs=0.06)


def test_order_and_nan_do_not_matter() -> None:
    z, r = furnace_profile(1.0, 5)
    rng = np.random.default_rng(0)
    perm = rng.permutation(z.size)
    zz = np.concatenate([z[perm], [3.0, 12.0]])
    rr = np.concatenate([r[perm], [np.nan, np.nan]])
    a = segment_profile(z, r)
    b = segment_profile(zz, rr)
    assert [s.to_dict() for s in a] == [s.to_dict() for s in b]


# ---- a single cylinder: the paper presets ------------------------------------------------------


@pytest.mark.parametrize("amplitude_m", [0.0, 0.02, 0.10])
def test_paper_cylinder_is_one_segment(amplitude_m: float) -> None:
    """R = 10 / (2 pi), 10 m high; what is left of the as-built distortion in the per-plane
    radius (a slow sine along the height) must not split the cylinder."""
    radius = 10.0 / (2 * np.pi)
    for seed in range(3):
        rng = np.random.default_rng(seed)
        z = np.arange(0.0, 10.0 + 1e-9, 0.05)
        r = (radius + amplitude_m * np.sin(2 * np.pi * z / 6.6 + rng.uniform(0, 2 * np.pi))
             + rng.normal(0.0, 0.003, z.size))
        keep = rng.random(z.size) > 0.05
        segs = segment_profile(z[keep], r[keep])
        assert [s.type for s in segs] == ["cylinder"]
        assert segs[0].params["radius"] == pytest.approx(radius, abs=max(0.01, amplitude_m))


# ---- deterioration, steps and wild radii ---------------------------------------------------


@pytest.mark.parametrize(("depth_m", "width_m"), [(-0.10, 1.0), (0.08, 1.5), (-0.05, 0.3)])
def test_bump_is_not_a_segment(depth_m: float, width_m: float) -> None:
    rng = np.random.default_rng(7)
    z = np.arange(0.0, 12.0, 0.05)
    r = 4.0 + rng.normal(0.0, 0.005, z.size)
    near = np.abs(z - 6.0) < width_m / 2
    r[near] += depth_m * 0.5 * (1 + np.cos(2 * np.pi * (z[near] - 6.0) / width_m))
    segs = segment_profile(z, r)
    assert [s.type for s in segs] == ["cylinder"]
    assert segs[0].params["radius"] == pytest.approx(4.0, abs=0.002)


def test_box_bump_between_segments_keeps_the_cone() -> None:
    z, r = furnace_profile(1.0, 6, bump_m=0.0)
    r = r.copy()
    r[np.abs(z - 15.0) < 0.5] -= 0.10  # a flat 10 cm scaffolding over 1 m
    segs = segment_profile(z, r)
    assert [s.type for s in segs] == FURNACE_TYPES
    np.testing.assert_allclose([s.z_min for s in segs[1:]], [7.2, 8.3, 22.05], atol=0.10)


def test_radius_step_gives_two_cylinders() -> None:
    rng = np.random.default_rng(1)
    z = np.arange(0.0, 10.0, 0.05)
    r = np.where(z < 4.0, 5.0, 5.3) + rng.normal(0.0, 0.005, z.size)
    segs = segment_profile(z, r)
    assert [s.type for s in segs] == ["cylinder", "cylinder"]
    assert 3.95 <= segs[0].z_max <= 4.0
    assert segs[0].params["radius"] == pytest.approx(5.0, abs=0.003)
    assert segs[1].params["radius"] == pytest.approx(5.3, abs=0.003)


def test_long_cone_is_one_cone() -> None:
    rng = np.random.default_rng(2)
    z = np.arange(0.0, 10.0, 0.05)
    r = 5.0 + 0.08 * z + rng.normal(0.0, 0.005, z.size)
    (only,) = segment_profile(z, r)
    assert only.type == "cone"
    assert only.params["radius_bottom"] == pytest.approx(5.0, abs=0.005)
    assert only.params["radius_top"] == pytest.approx(5.0 + 0.08 * z[-1], abs=0.005)


def test_wild_radii_are_ignored() -> None:
    rng = np.random.default_rng(3)
    z = np.arange(0.0, 6.0, 0.05)
    r = 3.0 + rng.normal(0.0, 0.004, z.size)
    r[[0, 40, 41, 90, z.size - 1]] += [1.5, -2.0, 0.6, 0.4, -1.0]
    (only,) = segment_profile(z, r)
    assert only.type == "cylinder"
    assert only.params["radius"] == pytest.approx(3.0, abs=0.002)


# ---- input checks ------------------------------------------------------------------------------


def test_bad_input_raises() -> None:
    with pytest.raises(ValueError, match="equal length"):
        segment_profile(np.arange(5.0), np.ones(4))
    with pytest.raises(ValueError, match="at least 4 planes"):
        segment_profile(np.arange(3.0), np.ones(3))
    with pytest.raises(ValueError, match="at least 4 planes"):
        segment_profile(np.arange(10.0) * 0.01, np.ones(10))  # 9 cm of profile
    with pytest.raises(ValueError, match="tolerance_m"):
        segment_profile(np.arange(10.0), np.ones(10), tolerance_m=0.0)


# ---- helpers against naive versions ------------------------------------------------------------


def _naive_line_sse(z: np.ndarray, r: np.ndarray, w: np.ndarray) -> float:
    a = np.stack([np.ones_like(z), z], axis=1) * np.sqrt(w)[:, None]
    coef = np.linalg.lstsq(a, r * np.sqrt(w), rcond=None)[0]
    e = r - (coef[0] + coef[1] * z)
    return float(w @ (e * e))


def test_best_kink_matches_brute_force() -> None:
    rng = np.random.default_rng(4)
    z = np.sort(rng.uniform(0.0, 3.0, 37))
    r = np.where(z < 1.3, 2.0, 2.0 + 0.4 * (z - 1.3)) + rng.normal(0.0, 0.01, z.size)
    w = rng.uniform(0.5, 2.0, z.size)
    for zj, window in ((None, np.inf), (1.2, 0.4)):
        sse, i = fits._best_kink(z, r, w, zj, window)
        brute = []
        for k in range(4, z.size - 3):
            if zj is not None and abs(0.5 * (z[k - 1] + z[k]) - zj) > window:
                continue
            brute.append((_naive_line_sse(z[:k], r[:k], w[:k])
                          + _naive_line_sse(z[k:], r[k:], w[k:]), k))
        best = min(brute)
        assert sse == pytest.approx(best[0], rel=1e-9)
        assert i == best[1]


def test_best_hinge_matches_brute_force() -> None:
    rng = np.random.default_rng(5)
    z = np.sort(rng.uniform(0.0, 2.0, 29))
    r = 1.0 + 0.1 * z + 0.5 * np.maximum(z - 0.9, 0) + rng.normal(0.0, 0.005, z.size)
    w = np.ones(z.size)
    got = fits._best_hinge(z, r, w, 1.0, 0.3)
    brute = np.inf
    for zs in np.linspace(max(0.7, z[3]), min(1.3, z[-4]), 500):
        a = np.stack([np.ones_like(z), z - zs, np.maximum(z - zs, 0)], axis=1)
        coef = np.linalg.lstsq(a, r, rcond=None)[0]
        brute = min(brute, float(np.sum((a @ coef - r) ** 2)))
    # the kernel searches a 1 cm grid: within a whisker of the (finer) brute force
    assert got == pytest.approx(brute, rel=0.05)
    assert got >= brute * (1 - 1e-9)


@pytest.mark.parametrize("sign", [1.0, -1.0])
@pytest.mark.parametrize("slope", [0.0, 0.3, -0.5])
def test_tangent_center_is_tangent(sign: float, slope: float) -> None:
    c0, zt, tube = 4.0, 2.0, 0.7
    zc, rc = fits._tangent_center(c0, slope, zt, tube, sign)
    coef = (zc, rc, tube, sign)
    assert fits._arc_eval(coef, np.array([zt]))[0] == pytest.approx(c0 + slope * zt, abs=1e-12)
    assert float(fits._arc_slope(coef, zt)) == pytest.approx(slope, abs=1e-12)


def test_local_noise_matches_the_noise() -> None:
    rng = np.random.default_rng(6)
    z = np.arange(0.0, 20.0, 0.05)
    keep = rng.random(z.size) > 0.2
    z = z[keep]
    sigma = np.where(z < 10.0, 0.004, 0.012)
    r = 3.0 + 0.02 * z + 0.3 * np.maximum(z - 5.0, 0) + rng.normal(0.0, 1.0, z.size) * sigma
    est = breaks._local_noise(z, r)
    np.testing.assert_allclose(np.median(est[z < 7.0]), 0.004, rtol=0.25)
    np.testing.assert_allclose(np.median(est[z > 13.0]), 0.012, rtol=0.25)


# ---- the compiled pieces against plain numpy ------------------------------------------------


def test_line_fit_matches_weighted_least_squares() -> None:
    rng = np.random.default_rng(7)
    z = np.sort(rng.uniform(10.0, 12.0, 41))
    r = 5.0 + 0.2 * z + rng.normal(0.0, 0.01, z.size)
    w = rng.uniform(0.5, 2.0, z.size)
    w[rng.choice(z.size, 9, replace=False)] = 0.0  # planes the fits ignore
    fit = fits._fit_line(z, r, w)
    assert fit is not None
    m = w > 0
    a = np.stack([np.ones(m.sum()), z[m]], axis=1) * np.sqrt(w[m])[:, None]
    coef = np.linalg.lstsq(a, r[m] * np.sqrt(w[m]), rcond=None)[0]
    e = r[m] - (coef[0] + coef[1] * z[m])
    np.testing.assert_allclose(fit.coef, coef, rtol=1e-9)
    assert fit.sse_w == pytest.approx(float(w[m] @ (e * e)), rel=1e-9)
    assert fit.sse_u == pytest.approx(float(e @ e), rel=1e-9)
    assert fit.n == int(m.sum())
    # one usable plane, or all at one height: no line
    assert fits._fit_line(z, r, np.where(np.arange(z.size) == 3, 1.0, 0.0)) is None
    assert fits._fit_line(np.full(5, 2.0), r[:5], np.ones(5)) is None


def _naive_tube_cost(z: np.ndarray, r: np.ndarray, w: np.ndarray, line: tuple[float, float],
                     zt: float, sign: float, tube: float) -> float:
    """Weighted SSE of the arc of radius ``tube`` tangent to ``line`` at zt, plane by plane."""
    zc, rc = fits._tangent_center(line[0], line[1], zt, tube, sign)
    total = 0.0
    for zi, ri, wi in zip(z, r, w, strict=True):
        model = rc + sign * np.sqrt(max(tube * tube - (zi - zc) ** 2, 0.0))
        total += wi * (model - ri) ** 2
    return total


@pytest.mark.parametrize(("sign", "slope"), [(1.0, 0.0), (-1.0, 0.0), (1.0, 0.25), (-1.0, -0.4)])
def test_tangent_tube_finds_the_arc(sign: float, slope: float) -> None:
    rng = np.random.default_rng(8)
    line, zt, tube = (3.0, slope), 1.0, 0.8
    zc, rc = fits._tangent_center(*line, zt, tube, sign)
    z = np.sort(rng.uniform(zt, zt + 0.5, 25))
    r = rc + sign * np.sqrt(tube * tube - (z - zc) ** 2) + rng.normal(0.0, 0.002, z.size)
    w = rng.uniform(0.5, 2.0, z.size)
    got = fits._tangent_tube(z, r, w, line, zt, sign)
    assert got is not None
    best_tube, cost = got
    assert cost == pytest.approx(_naive_tube_cost(z, r, w, line, zt, sign, best_tube), rel=1e-9)
    # the same search plane by plane: 64 log-spaced tubes from the least that covers the
    # planes to a flat arc, then three zooms of 17 around the best
    norm = np.hypot(1.0, slope)
    g = (slope if sign > 0 else -slope) / norm
    dz = z - zt
    t_min = max(max((d / (1 + g) for d in dz if d > 0), default=0.0),
                max((-d / (1 - g) for d in dz if d < 0), default=0.0)) * (1 + 1e-9)
    lo, hi = np.log(t_min), np.log(max(1e3 * (1.0 + z[-1] - z[0]), 10 * t_min))
    grid = np.linspace(lo, hi, 64)
    k = min(range(64), key=lambda i: _naive_tube_cost(z, r, w, line, zt, sign, np.exp(grid[i])))
    step = grid[1] - grid[0]
    for _ in range(3):
        grid = np.clip(np.linspace(grid[k] - step, grid[k] + step, 17), lo, hi)
        k = min(range(17),
                key=lambda i: _naive_tube_cost(z, r, w, line, zt, sign, np.exp(grid[i])))
        step = grid[1] - grid[0]
    assert best_tube == pytest.approx(np.exp(grid[k]), rel=1e-12)
    # and no tube on a fine grid does better than its last step allows (2e-4 in log(tube))
    brute = [_naive_tube_cost(z, r, w, line, zt, sign, t) for t in np.geomspace(0.3, 5.0, 3000)]
    assert cost <= min(brute) * (1 + 1e-4)
    assert best_tube == pytest.approx(tube, rel=0.05)
    # a plane at the tangent height alone bounds no tube
    assert fits._tangent_tube(np.array([zt]), np.array([3.0]), np.ones(1), line, zt, sign) is None


def test_window_medians_are_numpys() -> None:
    rng = np.random.default_rng(9)
    e = rng.normal(0.0, 1.0, 200)
    e[rng.choice(e.size, 30, replace=False)] = np.nan
    lo = rng.integers(0, 190, 60)
    hi = np.minimum(lo + rng.integers(0, 40, 60), e.size)
    got = breaks._window_medians(e, lo, hi, 3)
    for g, a, b in zip(got, lo, hi, strict=True):
        vals = e[a:b][np.isfinite(e[a:b])]
        if vals.size >= 3:
            assert g == np.median(vals)  # bit for bit, even counts included
        else:
            assert np.isnan(g)


@pytest.mark.parametrize("arc_above", [True, False])
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_tangent_jacobian_matches_finite_differences(arc_above: bool, sign: float) -> None:
    from scipy.optimize._numdiff import approx_derivative

    rng = np.random.default_rng(10)
    z = np.sort(rng.uniform(0.0, 1.0, 30))
    sw = rng.uniform(0.5, 2.0, z.size)
    p = np.array([5.0, 0.3, 0.5, 2.0])

    def residuals(q: np.ndarray) -> np.ndarray:
        c0, c1, zt, tube = q
        zc, rc = fits._tangent_center(c0, c1, zt, tube, sign)
        on_arc = z >= zt if arc_above else z < zt
        return np.where(on_arc, fits._arc_eval((zc, rc, tube, sign), z), c0 + c1 * z) * sw

    jac = fits._tangent_jacobian(p, z, sw, arc_above, sign)
    np.testing.assert_allclose(jac, approx_derivative(residuals, p, method="3-point"),
                               atol=1e-7)
