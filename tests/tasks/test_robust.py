"""Tests of the ``robust`` reference surface: a continuous profile plus an IRLS B-spline."""

from __future__ import annotations

import json
import math
import pickle

import numpy as np
import pytest

from furnace_wall.tasks.profile import Segment, profile_radius
from furnace_wall.tasks.surfaces import surface_class
from furnace_wall.tasks.surfaces.bspline import BSplineSurface
from furnace_wall.tasks.surfaces.robust import (
    HIST_BINS,
    RobustFit,
    RobustSurface,
    coarse_grid,
    continuous_profile,
    histogram_median,
    knot_grid,
    refine,
)
from furnace_wall.tasks.surfaces.spline_basis import evaluate_profile_table, evaluate_spline
from tests.helpers.walls import (
    PAPER,
    PAPER_R,
    TWO_PI,
    check_empty_band,
    fused_against_base_difference,
    paper_points,
    patch_errors,
)

KINKED = [
    Segment("cylinder", 0.0, 4.0, {"radius": 5.8}),
    Segment("cone", 4.0, 5.1, {"radius_bottom": 5.8, "radius_top": 6.4}),
    Segment("cylinder", 5.1, 10.0, {"radius": 6.4}),
]
# initial estimates a little off, so that they do not meet at the borders
KINKED_OFF = [
    Segment("cylinder", 0.0, 4.0, {"radius": 5.81}),
    Segment("cone", 4.0, 5.1, {"radius_bottom": 5.79, "radius_top": 6.42}),
    Segment("cylinder", 5.1, 10.0, {"radius": 6.39}),
]


# ---------------------------------------------------------------------------------------------
# pieces


def test_registered_under_its_method_name():
    assert surface_class("robust") is RobustSurface
    assert RobustSurface.method == "robust"


def test_continuous_profile_meets_at_borders_and_keeps_kinks():
    tab = continuous_profile(KINKED_OFF)
    for zb in (4.0, 5.1):
        below, d_below = evaluate_profile_table(tab, np.array([zb - 1e-9]))
        above, d_above = evaluate_profile_table(tab, np.array([zb]))
        assert abs(float(above[0] - below[0])) < 1e-8
        # the kink stays: slopes on the two sides differ by the cone's ~0.55
        assert abs(float(d_above[0] - d_below[0])) > 0.5
    # the initial profile jumps by 2 cm and 3 cm there
    raw = profile_radius(KINKED_OFF, np.array([4.0 - 1e-9, 4.0, 5.1 - 1e-9, 5.1]))[0]
    assert abs(raw[1] - raw[0]) > 0.015
    assert abs(raw[3] - raw[2]) > 0.025
    # segments that already meet are left exactly as they are
    z = np.linspace(-1.0, 11.0, 1001)
    np.testing.assert_allclose(evaluate_profile_table(continuous_profile(KINKED), z)[0],
                               profile_radius(KINKED, z)[0], rtol=0, atol=1e-12)


def test_knot_rule_from_feature_size():
    # the paper's 10 m x 10 m wall, 1 m features: spacing 1 m -> 10 x 10 spans
    grid = knot_grid(PAPER)
    assert (grid.n_theta, grid.n_z) == (10, 10)
    assert (grid.z_min, grid.z_max) == (0.0, 10.0)
    # halving the feature size doubles the spans
    grid = knot_grid(PAPER, max_feature_m=0.5)
    assert (grid.n_theta, grid.n_z) == (20, 20)
    # a furnace-size profile: 2 pi * mean R (about 6.1 m) around, 10 m high, even counts
    grid = knot_grid(KINKED, max_feature_m=1.5)
    mean_r = float(np.mean(profile_radius(KINKED, np.linspace(0, 10, 1001))[0]))
    assert grid.n_theta == 2 * round(np.pi * mean_r / 1.5) == 26
    assert grid.n_z == 6
    # never fewer than 4 spans
    grid = knot_grid(PAPER, max_feature_m=5.0)
    assert (grid.n_theta, grid.n_z) == (4, 4)
    with pytest.raises(ValueError, match="max_feature_m"):
        knot_grid(PAPER, max_feature_m=0.0)


def test_histogram_median_matches_numpy():
    rng = np.random.default_rng(1)
    e = np.abs(rng.normal(0.0, 0.003, 20011))
    gate = 0.3
    idx = np.minimum((np.sqrt(e / gate) * HIST_BINS).astype(int), HIST_BINS - 1)
    hist = np.bincount(idx, minlength=HIST_BINS)
    assert histogram_median(hist, gate) == pytest.approx(float(np.median(e)), rel=0.01)
    assert histogram_median(np.zeros(HIST_BINS, dtype=np.int64), gate) == 0.0


def test_robust_weights_downweigh_patches():
    # Tukey: a point past c * scale has no weight; Huber: 1 / u past k * scale
    th = np.linspace(0.05, 6.2, 400)
    z = np.full_like(th, 5.0)
    r = np.full_like(th, PAPER_R)
    r[:20] += 0.05  # 5 cm "patch" on 5 % of the points
    for weight, expect_zero in (("tukey", True), ("huber", False)):
        fit = RobustSurface.reducible(PAPER, weight=weight, n_theta_spans=4, n_z_spans=4)
        state = fit.update(fit.start(), fit.partial(fit.start(), th, z, r))[0]
        part = fit.partial(state, th, z, r)
        # weighted sum of weights is below the count by the patch's share
        assert part.moments.count == th.size
        if expect_zero:
            assert part.moments.sum_w < th.size - 19
        else:
            assert th.size - 20 < part.moments.sum_w < th.size


# ---------------------------------------------------------------------------------------------
# fits with known truth


@pytest.fixture(scope="module")
def large_with_patches():
    return paper_points(0.5, patches=True)


@pytest.fixture(scope="module")
def robust_large(large_with_patches):
    th, zz, r, *_ = large_with_patches
    return RobustSurface.fit(th, zz, r, PAPER)


def test_reproduces_the_papers_large_distortion():
    th, zz, r, smooth, *_ = paper_points(0.5, seed=2)
    surf = RobustSurface.fit(th, zz, r, PAPER)
    err = surf.evaluate(th, zz)[0] - smooth
    rms = float(np.sqrt(np.mean(err**2)))
    assert rms < 0.003, f"robust RMS error {rms * 1e3:.2f} mm on the 0.5 m sine"
    assert surf.info["converged"]


def test_recovers_patch_depths(large_with_patches, robust_large):
    th, zz, r, smooth, depth, core = large_with_patches
    res = r - robust_large.evaluate(th, zz)[0]
    err = patch_errors(res, core)
    assert float(np.median(np.abs(err))) <= 0.003
    assert float(np.max(np.abs(err))) < 0.008
    healthy = depth == 0
    assert float(np.mean(np.abs(res[healthy]) > 0.01)) < 0.005
    assert float(np.sqrt(np.mean((robust_large.evaluate(th, zz)[0] - smooth)[healthy] ** 2))) \
        < 0.003
    info = robust_large.info
    assert 5 <= info["passes"] <= 12
    assert info["coarse_passes"] == 3
    assert info["coarse_spans"] == [5, 5]
    assert 0.0025 < info["scale_m"] < 0.006  # the 3 mm noise, a little inflated by the patches
    # the unweighted paper method absorbs a good part of each patch: robust does much better
    plain = BSplineSurface.fit(th, zz, r, PAPER)
    err_plain = patch_errors(r - plain.evaluate(th, zz)[0], core)
    assert float(np.median(np.abs(err_plain))) > 3 * float(np.median(np.abs(err)))


def test_coarse_stage_on_every_kth_point_keeps_the_fit(large_with_patches, robust_large):
    """In memory on many points the coarse stage sees every k-th: on the paper's wall with
    k = 4 the patches are recovered as well, and the surface is the full coarse stage's to a
    hundredth of the 3 mm noise."""
    th, zz, r, smooth, depth, core = large_with_patches
    assert robust_large.info["coarse_stride"] == 1   # 250 k points: below 2 x COARSE_POINTS
    fast = RobustSurface.reducible(PAPER).fit_in_memory(th, zz, r, coarse_points=th.size // 4)
    assert fast.info["coarse_stride"] == 4
    assert fast.info["coarse_passes"] == 3
    res = r - fast.evaluate(th, zz)[0]
    err = patch_errors(res, core)
    assert float(np.median(np.abs(err))) <= 0.003
    assert float(np.max(np.abs(err))) < 0.008
    assert float(np.mean(np.abs(res[depth == 0]) > 0.01)) < 0.005
    moved = fast.evaluate(th, zz)[0] - robust_large.evaluate(th, zz)[0]
    assert 0.0 < float(np.sqrt(np.mean(moved**2))) < 3e-5   # measured 3 um


def test_huber_option_also_fits():
    th, zz, r, smooth, depth, core = paper_points(0.1, side=300, patches=True, seed=3)
    surf = RobustSurface.fit(th, zz, r, PAPER, weight="huber")
    res = r - surf.evaluate(th, zz)[0]
    assert surf.info["weight"] == "huber"
    assert float(np.median(np.abs(patch_errors(res, core)))) < 0.01
    with pytest.raises(ValueError, match="weight"):
        RobustSurface.reducible(PAPER, weight="cauchy")


def test_no_cm_residual_along_the_kinks():
    rng = np.random.default_rng(4)
    th, zz = np.meshgrid(np.arange(600) * TWO_PI / 600, (np.arange(250) + 0.5) * 0.04,
                         indexing="ij")
    th, zz = th.ravel(), zz.ravel()
    smooth = (profile_radius(KINKED, zz)[0] + 0.03 * np.sin(3 * th + 1) * np.sin(TWO_PI * zz / 8)
              + 0.02 * np.sin(2 * th) * np.cos(TWO_PI * zz / 12))
    r = smooth + 0.003 * rng.standard_normal(th.size)
    near = (np.abs(zz - 4.0) < 0.3) | (np.abs(zz - 5.1) < 0.3)
    for segs in (KINKED, KINKED_OFF):
        err = RobustSurface.fit(th, zz, r, segs).evaluate(th, zz)[0] - smooth
        assert np.abs(err[near]).max() < 0.005
        assert float(np.sqrt(np.mean(err**2))) < 0.001


def test_empty_band_stays_determined_and_smooth():
    check_empty_band(RobustSurface, seed=5)


def test_no_points_gives_the_profile():
    surf = RobustSurface.fit(np.empty(0), np.empty(0), np.empty(0), KINKED)
    z = np.linspace(0.0, 10.0, 11)
    np.testing.assert_allclose(surf.evaluate(np.ones_like(z), z)[0], profile_radius(KINKED, z)[0],
                               rtol=0, atol=1e-12)


def test_seam_and_derivatives():
    th, zz, r, *_ = paper_points(0.1, side=200, seed=6)
    segs = [Segment("cylinder", 2.5, 4.0, {"radius": PAPER_R}),
            Segment("cone", 4.0, 7.5, {"radius_bottom": PAPER_R, "radius_top": PAPER_R + 0.1})]
    surf = RobustSurface.fit(th, zz * 0.5 + 2.5, r, segs)
    assert surf.info["dropped"] == 0
    z = np.linspace(2.6, 7.4, 37)
    for a, b in zip(surf.evaluate(np.zeros_like(z), z),
                    surf.evaluate(np.full_like(z, TWO_PI - 1e-9), z), strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-7)
    rng = np.random.default_rng(7)
    t = rng.uniform(-1, 7, 150)
    z = rng.uniform(2.0, 8.0, 150)
    z = z[np.abs(z - 4.0) > 1e-3]  # the profile's kink
    t = t[: z.size]
    _, d_t, d_z = surf.evaluate(t, z)
    e = 1e-6
    fd_t = (surf.evaluate(t + e, z)[0] - surf.evaluate(t - e, z)[0]) / (2 * e)
    fd_z = (surf.evaluate(t, z + e)[0] - surf.evaluate(t, z - e)[0]) / (2 * e)
    np.testing.assert_allclose(d_t, fd_t, rtol=0, atol=1e-6)
    np.testing.assert_allclose(d_z, fd_z, rtol=0, atol=1e-6)


def _fit_in_chunks(fit: RobustFit, th, zz, r, bounds):
    state = fit.start()
    passes = 0
    while True:
        parts = [fit.partial(state, th[a:b], zz[a:b], r[a:b])
                 for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
        while len(parts) > 1:
            parts = [fit.combine(parts[i], parts[i + 1]) if i + 1 < len(parts) else parts[i]
                     for i in range(0, len(parts), 2)]
        state, done = fit.update(pickle.loads(pickle.dumps(state)),
                                 pickle.loads(pickle.dumps(parts[0])))
        passes += 1
        if done:
            return fit.finish(state), passes


def test_chunking_does_not_change_the_fit():
    th, zz, r, *_ = paper_points(0.5, side=181, patches=True, seed=8)
    rng = np.random.default_rng(9)
    order = rng.permutation(th.size)
    th, zz, r = th[order], zz[order], r[order]
    fit = RobustSurface.reducible(PAPER)
    fit = pickle.loads(pickle.dumps(fit))  # what the pipeline ships to its workers
    one, n_one = _fit_in_chunks(fit, th, zz, r, [0, th.size])
    cuts = np.sort(rng.choice(np.arange(1, th.size), 16, replace=False))
    many, n_many = _fit_in_chunks(fit, th, zz, r, [0, *cuts.tolist(), th.size])
    assert n_one == n_many == one.info["passes"]
    np.testing.assert_allclose(many.control, one.control, rtol=1e-9,
                               atol=1e-9 * float(np.abs(one.control).max()))
    assert one.info["scale_m"] == pytest.approx(many.info["scale_m"], rel=1e-12)


def test_passes_are_capped():
    th, zz, r, *_ = paper_points(0.5, side=150, patches=True, seed=10)
    surf = RobustSurface.fit(th, zz, r, PAPER, max_passes=2)  # stopped in the coarse stage
    assert surf.info["passes"] == surf.info["coarse_passes"] == 2
    assert not surf.info["converged"]
    assert surf.control.shape == (10, 13)  # still on the fine grid


def test_coarse_grid_is_nested_and_refines_exactly():
    fine = knot_grid(KINKED)
    coarse = coarse_grid(fine)
    assert (coarse.n_theta * 2, coarse.n_z * 2) == (fine.n_theta, fine.n_z)
    assert set(np.round(coarse.knots_z(), 12)) <= set(np.round(fine.knots_z(), 12))
    rng = np.random.default_rng(13)
    ctrl = rng.normal(0.0, 0.05, (coarse.m_theta, coarse.m_z))
    q = refine(coarse, ctrl, fine)
    t = rng.uniform(0, TWO_PI, 500)
    z = rng.uniform(-0.5, 10.5, 500)
    np.testing.assert_allclose(evaluate_spline(fine, q, t, z)[0],
                               evaluate_spline(coarse, ctrl, t, z)[0], rtol=0, atol=1e-10)
    # too few spans to halve: the same grid, and then no coarse stage
    small = knot_grid(PAPER, max_feature_m=1.6)
    assert (small.n_theta, small.n_z) == (6, 6)
    assert coarse_grid(small) == small
    assert RobustSurface.reducible(PAPER, max_feature_m=1.6).coarse_passes == 0


def test_coarse_stage_keeps_patches_larger_than_max_feature_out():
    # 1.3 m square patches (1.3 x the 1 m knot spacing), 1-15 cm deep, on a 6 m radius wall
    rng = np.random.default_rng(14)
    radius, height = 6.0, 10.0
    th, zz = np.meshgrid((np.arange(640) + 0.5) * TWO_PI / 640,
                         (np.arange(170) + 0.5) * height / 170, indexing="ij")
    th, zz = th.ravel(), zz.ravel()
    smooth = (radius + 0.03 * np.sin(TWO_PI * zz / 6.0) * np.sin(6 * th)
              + 0.03 * np.sin(TWO_PI * zz / 9 + 1) * np.sin(3 * th + 2))
    depth = np.zeros_like(th)
    core = np.full(th.shape, -1)
    depths = []
    for zc in (2.5, 7.0):
        for j in range(8):
            s = radius * ((th - (j + 0.5) * TWO_PI / 8 + np.pi) % TWO_PI - np.pi)
            d = (1 if (j + (zc > 5)) % 2 else -1) * (0.01 + 0.02 * j)
            depth[(np.abs(s) <= 0.65) & (np.abs(zz - zc) <= 0.65)] = d
            core[(np.abs(s) <= 0.39) & (np.abs(zz - zc) <= 0.39)] = len(depths)
            depths.append(d)
    r = smooth + depth + 0.003 * rng.standard_normal(th.size)
    segs = [Segment("cylinder", 0.0, height, {"radius": radius})]
    healthy = depth == 0

    def score(surf):
        res = r - surf.evaluate(th, zz)[0]
        err = [float(np.median(res[core == k])) - d for k, d in enumerate(depths)]
        return float(np.max(np.abs(err))), float(np.mean(np.abs(res[healthy]) > 0.01))

    worst, false_alarm = score(RobustSurface.fit(th, zz, r, segs))
    assert worst < 0.012
    assert false_alarm < 0.003
    # negative control: one grid only, the reweighting locks onto the larger patches
    worst_single, _ = score(RobustSurface.fit(th, zz, r, segs, coarse_passes=0))
    assert worst_single > 0.02


def test_params_round_trip_through_json(robust_large):
    params = json.loads(json.dumps(robust_large.to_params()))
    back = RobustSurface.from_params(params)
    rng = np.random.default_rng(11)
    t = rng.uniform(-1, 7, 300)
    z = rng.uniform(-1, 11, 300)
    for a, b in zip(robust_large.evaluate(t, z), back.evaluate(t, z), strict=True):
        np.testing.assert_array_equal(a, b)
    assert np.asarray(params["control_m"]).shape == (10, 13)
    assert len(params["grid"]["knots_z_m"]) == 10 + 7
    with pytest.raises(ValueError, match="not robust"):
        RobustSurface.from_params({**params, "method": "bspline"})


def test_nan_points_are_skipped():
    th, zz, r, *_ = paper_points(0.1, side=120, seed=12)
    clean = RobustSurface.fit(th, zz, r, PAPER)
    r2 = r.copy()
    r2[::5] = np.nan
    dirty = RobustSurface.fit(th, zz, r2, PAPER)
    assert dirty.info["n_points"] == int(np.isfinite(r2).sum())
    assert np.abs(dirty.evaluate(th, zz)[0] - clean.evaluate(th, zz)[0]).max() < 0.003
    assert math.isnan(float(clean.evaluate(np.array([np.nan]), np.array([1.0]))[0][0]))


@pytest.mark.parametrize("n", [1, 257, 1003])
def test_fused_difference_is_the_base_formula(n):
    """``RobustSurface.difference`` (fused, in blocks of 256 points) against the interface's
    formula from ``evaluate``: the kinked profile plus a random correction, NaN inputs."""
    from furnace_wall.tasks.surfaces.spline_basis import SplineGrid

    rng = np.random.default_rng(n)
    grid = SplineGrid(10, 8, 0.0, 10.0)
    surface = RobustSurface(KINKED_OFF, grid, rng.normal(0.0, 0.05, (grid.m_theta, grid.m_z)))
    theta = rng.uniform(-1.0, 7.5, n)
    z = rng.uniform(-1.0, 11.0, n)
    r = surface.evaluate(theta, z)[0] + rng.normal(0.0, 0.05, n)
    theta[::97] = np.nan
    z[5::101] = np.nan
    r[7::89] = np.nan
    fused_against_base_difference(surface, theta, z, r, atol=1e-15)


def test_evaluate_is_the_profile_plus_the_spline():
    """The surface's kernel (cells in power form) against the profile table plus
    ``evaluate_spline`` (basis functions): values and derivatives, past both ends too."""
    from furnace_wall.tasks.surfaces.spline_basis import SplineGrid

    rng = np.random.default_rng(21)
    grid = SplineGrid(10, 8, 0.0, 10.0)
    ctrl = rng.normal(0.0, 0.05, (grid.m_theta, grid.m_z))
    surface = RobustSurface(KINKED_OFF, grid, ctrl)
    t = rng.uniform(-1.0, 7.5, 401)
    z = rng.uniform(-1.0, 11.0, 401)
    c, c_t, c_z = evaluate_spline(grid, ctrl, t, z)
    r0, d0 = surface.profile(z)
    for got, want in zip(surface.evaluate(t, z), (r0 + c, c_t, d0 + c_z), strict=True):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-11)
