"""Tests of the spline basis (``furnace_wall.tasks.surfaces.spline_basis``) and the ``bspline`` surface."""

from __future__ import annotations

import json
import math
import pickle

import numpy as np
import pytest
from scipy.interpolate import BSpline

from furnace_wall.tasks.profile import Segment, profile_radius
from furnace_wall.tasks.surfaces import surface_class
from furnace_wall.tasks.surfaces.bspline import BSplineFit, BSplineSurface
from furnace_wall.tasks.surfaces.spline_basis import (
    SplineGrid,
    accumulate_moments,
    evaluate_profile_table,
    evaluate_spline,
    normal_equations,
    penalty_matrix,
    profile_table,
    residual_sum_squares,
    solve_penalised,
    vector_from_control,
)
from tests.helpers.walls import (
    PAPER,
    PAPER_R,
    TWO_PI,
    check_empty_band,
    fused_against_base_difference,
    paper_points,
    patch_errors,
)

# cylinder - cone - cylinder, furnace-like (R 5.8 -> 6.4 m over a 1.1 m cone)
KINKED = [
    Segment("cylinder", 0.0, 4.0, {"radius": 5.8}),
    Segment("cone", 4.0, 5.1, {"radius_bottom": 5.8, "radius_top": 6.4}),
    Segment("cylinder", 5.1, 10.0, {"radius": 6.4}),
]


# ---------------------------------------------------------------------------------------------
# naive references


def _basis_funs(span: int, x: float, knots: list[float]) -> list[float]:
    """The 4 non-zero cubic B-splines N_{span-3..span} at x (NURBS book A2.2); for x outside
    [knots[span], knots[span+1]) the same span's polynomials, extended."""
    n = [1.0, 0.0, 0.0, 0.0]
    left = [0.0] * 4
    right = [0.0] * 4
    for j in range(1, 4):
        left[j] = x - knots[span + 1 - j]
        right[j] = knots[span + j] - x
        saved = 0.0
        for r in range(j):
            temp = n[r] / (right[r + 1] + left[j - r])
            n[r] = saved + right[r + 1] * temp
            saved = left[j - r] * temp
        n[j] = saved
    return n


def naive_row(grid: SplineGrid, theta: float, z: float) -> np.ndarray:
    """The basis values of every control point at (theta, z), as ``ctrl[i_theta, i_z]``, by de
    Boor's basis on explicit knot vectors in plain Python."""
    h = TWO_PI / grid.n_theta
    u = (theta % TWO_PI) / h
    su = min(int(math.floor(u)), grid.n_theta - 1)
    # uniform knots j h, j = -3 .. n + 3; control i is the B-spline starting at knot i - 2
    kt = [(j - 3) * h for j in range(grid.n_theta + 7)]
    bt = _basis_funs(su + 3, (theta % TWO_PI), kt)
    kz = list(grid.knots_z())
    hz = (grid.z_max - grid.z_min) / grid.n_z
    sv = min(max(int(math.floor((z - grid.z_min) / hz)), 0), grid.n_z - 1)
    bz = _basis_funs(sv + 3, z, kz)
    row = np.zeros((grid.m_theta, grid.m_z))
    for a in range(4):
        iu = (su - 1 + a) % grid.n_theta
        for b in range(4):
            row[iu, sv + b] += bt[a] * bz[b]
    return row


def naive_surface(grid: SplineGrid, ctrl: np.ndarray, theta: float, z: float) -> float:
    """S(theta, z) from :func:`naive_row`."""
    return float(np.sum(naive_row(grid, theta, z) * ctrl))


# ---------------------------------------------------------------------------------------------
# spline basis


@pytest.mark.parametrize("n_z", [1, 2, 5, 8])
def test_clamped_basis_matches_scipy(n_z):
    grid = SplineGrid(5, n_z, -1.0, 2.5)
    rng = np.random.default_rng(n_z)
    ctrl = rng.normal(size=(grid.m_theta, grid.m_z))
    ctrl[:] = ctrl[0]  # constant around: S(theta, z) is the 1-D clamped spline of row 0
    z = np.concatenate([rng.uniform(-1.0, 2.5, 37), [-1.0, 2.5]])
    ref = BSpline(grid.knots_z(), ctrl[0], 3)(z)
    got, _, _ = evaluate_spline(grid, ctrl, np.zeros_like(z), z)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)


def test_evaluate_matches_naive_de_boor():
    grid = SplineGrid(7, 3, 1.0, 4.0)
    rng = np.random.default_rng(1)
    ctrl = rng.normal(size=(grid.m_theta, grid.m_z))
    theta = rng.uniform(-7.0, 13.0, 53)  # any angle (periodic)
    z = rng.uniform(0.3, 4.6, 53)        # some outside [1, 4]: the end polynomials extended
    got, _, _ = evaluate_spline(grid, ctrl, theta, z)
    ref = [naive_surface(grid, ctrl, t, zz) for t, zz in zip(theta, z, strict=True)]
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-11)


def test_grid_rejects_bad_sizes():
    with pytest.raises(ValueError, match="n_theta"):
        SplineGrid(3, 4, 0.0, 1.0)
    with pytest.raises(ValueError, match="empty"):
        SplineGrid(8, 4, 1.0, 1.0)


@pytest.mark.parametrize(("n_theta", "n_z"), [(4, 1), (5, 3), (9, 2)])
def test_normal_equations_match_design_matrix(n_theta, n_z):
    grid = SplineGrid(n_theta, n_z, 1.0, 4.0)
    rng = np.random.default_rng(n_theta)
    n = 613
    theta = rng.uniform(-1.0, 8.0, n)
    z = rng.uniform(0.5, 4.5, n)
    y = rng.normal(size=n)
    w = rng.uniform(0.0, 1.0, n)
    mom = accumulate_moments(grid, theta, z, y, w)
    ne = normal_equations(grid, mom)
    design = np.array([vector_from_control(grid, naive_row(grid, t, zz))
                       for t, zz in zip(theta, z, strict=True)])
    a_ref = design.T @ (w[:, None] * design)
    np.testing.assert_allclose(ne.dense(), a_ref, rtol=0, atol=1e-10 * np.abs(a_ref).max())
    np.testing.assert_allclose(ne.b, design.T @ (w * y), rtol=0, atol=1e-10)
    # the penalised solve and its residual sum of squares against dense linear algebra
    lam = 1e-4
    pen = penalty_matrix(grid) * n * lam / grid.n_control
    x_ref = np.linalg.solve(a_ref + pen, design.T @ (w * y))
    q = solve_penalised(grid, ne, n, lam)
    np.testing.assert_allclose(vector_from_control(grid, q), x_ref, rtol=0, atol=1e-9)
    rss = float(np.sum(w * (y - design @ x_ref) ** 2))
    assert residual_sum_squares(grid, ne, mom, q) == pytest.approx(rss, rel=1e-9)


def test_penalty_is_sum_of_squared_second_differences():
    grid = SplineGrid(6, 4, 0.0, 1.0)
    rng = np.random.default_rng(2)
    q = rng.normal(size=(grid.m_theta, grid.m_z))
    around = sum((q[(i - 1) % 6, j] - 2 * q[i, j] + q[(i + 1) % 6, j]) ** 2
                 for i in range(6) for j in range(grid.m_z))
    along = sum((q[i, j] - 2 * q[i, j + 1] + q[i, j + 2]) ** 2
                for i in range(6) for j in range(grid.m_z - 2))
    x = vector_from_control(grid, q)
    assert x @ penalty_matrix(grid) @ x == pytest.approx(around + along, rel=1e-12)


def test_profile_table_matches_profile_radius():
    segs = KINKED + [Segment("torus", 10.0, 10.85, {"center_z": 10.0, "center_r": 5.4,
                                                    "tube_radius": 1.0, "sign": 1.0})]
    z = np.linspace(-1.0, 11.5, 2001)
    r_ref, d_ref = profile_radius(segs, z)
    r, d = evaluate_profile_table(profile_table(segs), z)
    np.testing.assert_allclose(r, r_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(d, d_ref, rtol=0, atol=1e-9)


# ---------------------------------------------------------------------------------------------
# the bspline surface


@pytest.fixture(scope="module")
def paper_large():
    return paper_points(0.5)


@pytest.fixture(scope="module")
def paper_large_fit(paper_large):
    th, zz, r, *_ = paper_large
    return BSplineSurface.fit(th, zz, r, PAPER)


def test_registered_under_its_method_name():
    assert surface_class("bspline") is BSplineSurface
    assert BSplineSurface.method == "bspline"


def test_periodic_seam(paper_large_fit):
    z = np.linspace(0.1, 9.9, 41)
    eps = 1e-9
    at0 = paper_large_fit.evaluate(np.zeros_like(z), z)
    at2pi = paper_large_fit.evaluate(np.full_like(z, TWO_PI - eps), z)
    for a, b in zip(at0, at2pi, strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-7)
    # second derivative too: a central difference straddling the seam equals one beside it
    h = 1e-3
    def d2(t):
        return (paper_large_fit.evaluate(np.full_like(z, t + h), z)[0]
                - 2 * paper_large_fit.evaluate(np.full_like(z, t), z)[0]
                + paper_large_fit.evaluate(np.full_like(z, t - h), z)[0]) / h**2
    np.testing.assert_allclose(d2(0.0), d2(TWO_PI), rtol=0, atol=1e-5)


def test_derivatives_match_finite_differences():
    th, zz, r, *_ = paper_points(0.05, side=120, seed=5)
    surf = BSplineSurface.fit(th, zz, r, [Segment("cylinder", 0.0, 4.0, {"radius": PAPER_R}),
                                                Segment("cylinder", 4.0, 10.0,
                                                        {"radius": PAPER_R})])
    rng = np.random.default_rng(7)
    t = rng.uniform(0, TWO_PI, 200)
    z = rng.uniform(-0.5, 10.5, 200)
    z = z[np.abs(z - 4.0) > 1e-3]  # a region border is a (documented) jump
    t = t[: z.size]
    _, d_t, d_z = surf.evaluate(t, z)
    e = 1e-6
    fd_t = (surf.evaluate(t + e, z)[0] - surf.evaluate(t - e, z)[0]) / (2 * e)
    fd_z = (surf.evaluate(t, z + e)[0] - surf.evaluate(t, z - e)[0]) / (2 * e)
    np.testing.assert_allclose(d_t, fd_t, rtol=0, atol=1e-6)
    np.testing.assert_allclose(d_z, fd_z, rtol=0, atol=1e-6)


def test_reproduces_the_papers_large_distortion(paper_large, paper_large_fit):
    th, zz, _r, smooth, *_ = paper_large
    err = paper_large_fit.evaluate(th, zz)[0] - smooth
    rms = float(np.sqrt(np.mean(err**2)))
    assert rms < 0.004, f"bspline 8x8 RMS error {rms * 1e3:.2f} mm on the 0.5 m sine"
    # the 0.3 m gate about the cylinder cut the 0.5 m crests: the fit re-gated once
    settings = paper_large_fit.to_params()["settings"]
    assert settings["passes"] == 2
    assert settings["dropped_last_pass"] == 0


def test_unweighted_spline_absorbs_part_of_each_patch():
    th, zz, r, _smooth, _depth, core = paper_points(0.5, patches=True)
    surf = BSplineSurface.fit(th, zz, r, PAPER)
    err = patch_errors(r - surf.evaluate(th, zz)[0], core)
    depth = np.array([0.01 * (p % 9 + 1) for p in range(18)])
    absorbed = -err * np.sign([1] * 9 + [-1] * 9) / depth
    # the paper's method under-reports patches by a sizeable fraction (roughly a quarter)
    assert 0.1 < float(np.median(absorbed)) < 0.5


def test_one_region_per_segment_keeps_the_kinks():
    rng = np.random.default_rng(3)
    th, zz = np.meshgrid(np.arange(600) * TWO_PI / 600, (np.arange(250) + 0.5) * 0.04,
                         indexing="ij")
    th, zz = th.ravel(), zz.ravel()
    smooth = (profile_radius(KINKED, zz)[0] + 0.03 * np.sin(3 * th + 1) * np.sin(TWO_PI * zz / 8)
              + 0.02 * np.sin(2 * th) * np.cos(TWO_PI * zz / 12))
    r = smooth + 0.003 * rng.standard_normal(th.size)
    near = (np.abs(zz - 4.0) < 0.3) | (np.abs(zz - 5.1) < 0.3)
    err = BSplineSurface.fit(th, zz, r, KINKED).evaluate(th, zz)[0] - smooth
    assert np.abs(err[near]).max() < 0.008
    # negative control: one spline stretched across both kinks leaves centimetres there
    one = BSplineSurface.fit(th, zz, r, [Segment("cylinder", 0.0, 10.0, {"radius": 6.1})])
    assert np.abs((one.evaluate(th, zz)[0] - smooth)[near]).max() > 0.03


def test_empty_band_stays_determined_and_smooth():
    check_empty_band(BSplineSurface, seed=4)


def test_region_without_points_keeps_its_segment():
    th, zz, r, *_ = paper_points(0.0, side=100, seed=6)
    segs = [Segment("cylinder", 0.0, 10.0, {"radius": PAPER_R}),
            Segment("cone", 10.0, 12.0, {"radius_bottom": PAPER_R, "radius_top": PAPER_R + 0.2})]
    surf = BSplineSurface.fit(th, zz, r, segs)
    assert [g.n_points for g in surf.regions] == [th.size, 0]
    z = np.linspace(10.0, 12.0, 9)
    got = surf.evaluate(np.full_like(z, 1.0), z)[0]
    np.testing.assert_allclose(got, profile_radius(segs, z)[0], rtol=0, atol=1e-9)


def test_gate_drops_inner_structures():
    th, zz, r, smooth, *_ = paper_points(0.05, side=200, seed=8)
    pipe = (th > 1.0) & (th < 1.3)
    r = np.where(pipe, r - 0.8, r)  # a pipe 0.8 m in front of the wall
    surf = BSplineSurface.fit(th, zz, r, PAPER)
    err = surf.evaluate(th, zz)[0] - smooth
    assert np.abs(err).max() < 0.01
    assert surf.to_params()["settings"]["dropped_last_pass"] == int(pipe.sum())


def test_nan_points_are_skipped_and_nan_evaluates_to_nan():
    th, zz, r, *_ = paper_points(0.05, side=80, seed=9)
    clean = BSplineSurface.fit(th, zz, r, PAPER)
    r_nan = r.copy()
    r_nan[::7] = np.nan
    th_nan = th.copy()
    th_nan[3::11] = np.nan
    dirty = BSplineSurface.fit(th_nan, zz, r_nan, PAPER)
    assert dirty.regions[0].n_points == int(np.sum(np.isfinite(r_nan) & np.isfinite(th_nan)))
    assert np.abs(dirty.evaluate(th, zz)[0] - clean.evaluate(th, zz)[0]).max() < 0.003
    out = clean.evaluate(np.array([np.nan, 1.0]), np.array([1.0, np.nan]))
    assert all(np.all(np.isnan(a)) for a in out)


def _fit_in_chunks(fit: BSplineFit, th, zz, r, bounds):
    state = fit.start()
    while True:
        parts = [fit.partial(state, th[a:b], zz[a:b], r[a:b])
                 for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
        # a tree: pairwise sums
        while len(parts) > 1:
            parts = [fit.combine(parts[i], parts[i + 1]) if i + 1 < len(parts) else parts[i]
                     for i in range(0, len(parts), 2)]
        state, done = fit.update(pickle.loads(pickle.dumps(state)),
                                 pickle.loads(pickle.dumps(parts[0])))
        if done:
            return fit.finish(state)


def test_chunking_does_not_change_the_fit():
    th, zz, r, *_ = paper_points(0.5, side=151, seed=10)
    rng = np.random.default_rng(11)
    order = rng.permutation(th.size)
    th, zz, r = th[order], zz[order], r[order]
    fit = BSplineSurface.reducible([Segment("cylinder", 0.0, 4.0, {"radius": PAPER_R}),
                                    Segment("cylinder", 4.0, 10.0, {"radius": PAPER_R})])
    fit = pickle.loads(pickle.dumps(fit))  # what the pipeline ships to its workers
    one = _fit_in_chunks(fit, th, zz, r, [0, th.size])
    cuts = np.sort(rng.choice(np.arange(1, th.size), 12, replace=False))
    many = _fit_in_chunks(fit, th, zz, r, [0, *cuts.tolist(), th.size])
    assert one.to_params()["settings"]["passes"] == 2  # the re-gating pass too
    for a, b in zip(one.regions, many.regions, strict=True):
        np.testing.assert_allclose(b.ctrl, a.ctrl, rtol=1e-9, atol=0)
        assert a.n_points == b.n_points > 5000


def test_params_round_trip_through_json(paper_large_fit):
    params = json.loads(json.dumps(paper_large_fit.to_params()))
    back = BSplineSurface.from_params(params)
    rng = np.random.default_rng(12)
    t = rng.uniform(-1, 7, 300)
    z = rng.uniform(-1, 11, 300)
    for a, b in zip(paper_large_fit.evaluate(t, z), back.evaluate(t, z), strict=True):
        np.testing.assert_array_equal(a, b)
    region = params["regions"][0]
    assert len(region["knots_z_m"]) == 8 + 7
    assert len(region["knots_theta_rad"]) == 9
    assert np.asarray(region["control_m"]).shape == (8, 11)
    with pytest.raises(ValueError, match="not bspline"):
        BSplineSurface.from_params({**params, "method": "robust"})


def test_difference_is_signed_along_the_normal(paper_large_fit):
    z = np.array([2.0, 7.5])
    t = np.array([0.4, 2.2])
    ref = paper_large_fit.evaluate(t, z)[0]
    d = paper_large_fit.difference(t, z, ref + 0.02)
    assert np.all(d > 0)
    assert np.all(d <= 0.02)


def _difference_points(rng, n, z_lo, z_hi, radius):
    theta = rng.uniform(-1.0, 7.5, n)
    z = rng.uniform(z_lo, z_hi, n)
    r = radius(theta, z) + rng.normal(0.0, 0.05, n)
    theta[::97] = np.nan
    z[5::101] = np.nan
    r[7::89] = np.nan
    return theta, z, r


@pytest.mark.parametrize("n", [1, 255, 1003])
def test_fused_difference_is_the_base_formula(n):
    """``BSplineSurface.difference`` (fused, in blocks of 256 points) against the interface's
    formula from ``evaluate``, over three regions with their own control points, heights past
    the ends, NaN inputs."""
    from furnace_wall.tasks.surfaces.bspline import BSplineRegion

    rng = np.random.default_rng(n)
    regions = []
    for seg in KINKED:
        grid = SplineGrid(8, 5, seg.z_min, seg.z_max)
        ctrl = 6.0 + rng.normal(0.0, 0.1, (grid.m_theta, grid.m_z))
        regions.append(BSplineRegion(grid, ctrl, 1, 0.0))
    surface = BSplineSurface(regions)
    theta, z, r = _difference_points(rng, n, -1.0, 11.0,
                                     lambda t, zz: surface.evaluate(t, zz)[0])
    fused_against_base_difference(surface, theta, z, r, atol=1e-15)


@pytest.mark.parametrize(("n", "kd"), [(1, 0), (7, 6), (13, 5), (101, 31)])
def test_band_cholesky_solves_like_a_dense_solver(n, kd):
    from furnace_wall.tasks.surfaces.spline_basis import solve_band_cholesky

    rng = np.random.default_rng(n)
    ab = np.zeros((kd + 1, n))
    ab[0] = 2.0 * kd + 1.5
    for d in range(1, kd + 1):
        ab[d, :n - d] = rng.uniform(-1.0, 1.0, n - d)
    dense = np.zeros((n, n))
    for d in range(kd + 1):
        i = np.arange(n - d)
        dense[i + d, i] = ab[d, :n - d]
        dense[i, i + d] = ab[d, :n - d]
    b = rng.normal(size=n)
    keep = ab.copy()
    x = solve_band_cholesky(ab, b)
    np.testing.assert_allclose(x, np.linalg.solve(dense, b), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(ab, keep)   # the band is not overwritten
    ab[0, n // 2] = -1.0                      # not positive definite
    assert solve_band_cholesky(ab, b) is None


@pytest.mark.parametrize(("n_theta", "n_z"), [(4, 1), (7, 3), (38, 22)])
def test_cells_in_power_form_evaluate_like_the_basis(n_theta, n_z):
    """``cell_coefficients`` + the surfaces' kernels against ``evaluate_spline`` (basis functions
    and control points): values and both derivatives, any angle, heights past both ends."""
    from furnace_wall.tasks.surfaces.bspline import BSplineRegion
    from furnace_wall.tasks.surfaces.spline_basis import cell_coefficients

    grid = SplineGrid(n_theta, n_z, 1.0, 4.0)
    rng = np.random.default_rng(n_theta)
    ctrl = 5.0 + rng.normal(size=(grid.m_theta, grid.m_z))
    assert cell_coefficients(grid, ctrl).shape == (n_theta, n_z, 4, 4)
    kt, kz = grid.knots_theta(), grid.knots_z()[3:-3]   # on the knots too
    theta = np.concatenate([rng.uniform(-7.0, 13.0, 301), kt, rng.uniform(0.0, 7.0, kz.size)])
    z = np.concatenate([rng.uniform(0.3, 4.6, 301), rng.uniform(1.0, 4.0, kt.size), kz])
    surface = BSplineSurface([BSplineRegion(grid, ctrl, 1, 0.0)])
    for got, want in zip(surface.evaluate(theta, z), evaluate_spline(grid, ctrl, theta, z),
                         strict=True):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-11)
    with pytest.raises(ValueError, match="control points"):
        cell_coefficients(grid, ctrl[:, :-1])
