"""Tests of the nominal reference surface and the offset surfaces of revolution it is made of."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.optimize import brentq

from furnace_wall.tasks.profile import Segment, profile_radius, segment_index
from furnace_wall.tasks.surfaces.nominal import (
    FittedSegment,
    NominalSurface,
    fit_segment,
    select_segment_points,
)
from furnace_wall.tasks.surfaces.revolution import (
    evaluate_offset_profile,
    offset_revolution_radius,
    segment_table,
)
from tests.helpers.walls import fused_against_base_difference

TWO_PI = 2.0 * np.pi

# a furnace-size profile (paper Table 1 heights): cylinder, cone, cylinder, torus fillet tangent
# to the cylinder below it (center_z at its bottom, center_r + tube = the cylinder's radius)
FURNACE = [
    Segment("cylinder", 0.0, 7.2, {"radius": 5.8}),
    Segment("cone", 7.2, 8.3, {"radius_bottom": 5.8, "radius_top": 6.4}),
    Segment("cylinder", 8.3, 22.05, {"radius": 6.4}),
    Segment(
        "torus", 22.05, 22.9, {"center_z": 22.05, "center_r": 5.2, "tube_radius": 1.2, "sign": 1.0}
    ),
]
OFFSETS = [(0.03, -0.02), (0.025, -0.015), (-0.01, 0.04), (-0.012, 0.035)]
# initial estimates, as the segmentation would give them: about the map axis, a little off
INITIAL = [
    Segment("cylinder", 0.0, 7.2, {"radius": 5.84}),
    Segment("cone", 7.2, 8.3, {"radius_bottom": 5.77, "radius_top": 6.45}),
    Segment("cylinder", 8.3, 22.05, {"radius": 6.37}),
    Segment(
        "torus", 22.05, 22.9, {"center_z": 22.0, "center_r": 5.25, "tube_radius": 1.15, "sign": 1.0}
    ),
]


def surface_points(seg, offset, n, rng, noise_m=0.0, z_range=None):
    """Points on a segment's surface about its own axis through ``offset``, in map (theta, z, r).

    Built from the surface's own parametrisation (angle about its axis, height), with Gaussian
    noise along the surface normal: independent of the ray formula under test.
    """
    a, b = offset
    z_lo, z_hi = z_range if z_range is not None else (seg.z_min, seg.z_max)
    phi = rng.uniform(0.0, TWO_PI, n)
    z = rng.uniform(z_lo, z_hi, n)
    rho, drho = seg.radius(z)
    norm = np.sqrt(1.0 + drho**2)
    e = rng.normal(0.0, noise_m, n) if noise_m else np.zeros(n)
    rr = rho + e / norm
    zz = z - e * drho / norm
    x = a + rr * np.cos(phi)
    y = b + rr * np.sin(phi)
    return np.mod(np.arctan2(y, x), TWO_PI), zz, np.hypot(x, y)


def ray_truth(seg, offset, theta, z):
    """Distance from the map axis along each ray to the true surface, by root finding."""
    a, b = offset
    out = np.empty(len(theta))
    for i, (t, zi) in enumerate(zip(theta, z, strict=True)):
        rho = float(seg.radius(np.array(zi))[0])

        def f(s, t=t, rho=rho):
            return math.hypot(s * math.cos(t) - a, s * math.sin(t) - b) - rho

        out[i] = brentq(f, 0.0, 3.0 * rho, xtol=1e-14, rtol=1e-15)
    return out


def fitted_truth(segments, offsets):
    return NominalSurface(
        [FittedSegment(s, o, 0.0, 0, True) for s, o in zip(segments, offsets, strict=True)]
    )


# ---------------------------------------------------------------- offset revolution geometry


def test_offset_revolution_radius_matches_ray_intersection():
    rng = np.random.default_rng(0)
    for seg, off in zip(FURNACE, OFFSETS, strict=True):
        theta = rng.uniform(0, TWO_PI, 40)
        z = rng.uniform(seg.z_min, seg.z_max, 40)
        rho, drho = seg.radius(z)
        radius, _, _ = offset_revolution_radius(theta, off[0], off[1], rho, drho)
        np.testing.assert_allclose(radius, ray_truth(seg, off, theta, z), rtol=0, atol=1e-10)


def test_offset_revolution_radius_misses_give_nan():
    radius, d_theta, d_z = offset_revolution_radius(
        np.array([0.0, np.pi / 2]), 0.0, 2.0, np.array([1.0, 1.0]), np.zeros(2)
    )
    assert np.isnan(radius[0])
    assert np.isnan(d_theta[0])
    assert np.isnan(d_z[0])
    assert radius[1] == pytest.approx(3.0)


def test_kernel_matches_numpy_path_and_segment_index():
    """The fused kernel against Segment.radius + numpy ray formula + segment_index, including
    heights below/above the profile and exactly on borders."""
    rng = np.random.default_rng(1)
    table = segment_table(FURNACE, OFFSETS)
    z = np.concatenate(
        [rng.uniform(-2.0, 24.0, 997), [s.z_min for s in FURNACE] + [s.z_max for s in FURNACE]]
    )
    theta = rng.uniform(-1.0, 7.5, z.size)  # also outside [0, 2 pi)
    got = evaluate_offset_profile(theta, z, table)
    idx = segment_index(FURNACE, z)
    for k, (seg, off) in enumerate(zip(FURNACE, OFFSETS, strict=True)):
        m = idx == k
        rho, drho = seg.radius(z[m])
        want = offset_revolution_radius(theta[m], off[0], off[1], rho, drho)
        for g, w in zip(got, want, strict=True):
            np.testing.assert_allclose(g[m], w, rtol=1e-13, atol=1e-13)
    # zero offsets: the map-axis profile itself
    radius, d_theta, d_z = evaluate_offset_profile(theta, z, segment_table(FURNACE, [(0, 0)] * 4))
    want_r, want_dz = profile_radius(FURNACE, z)
    np.testing.assert_allclose(radius, want_r, rtol=1e-14)
    np.testing.assert_allclose(d_z, want_dz, rtol=1e-12, atol=1e-14)
    assert np.all(d_theta == 0.0)


def test_kernel_broadcasts_and_propagates_nan():
    table = segment_table(FURNACE[:1], OFFSETS[:1])
    radius, _, _ = evaluate_offset_profile(
        np.linspace(0, 1, 3)[:, None], np.array([1.0, np.nan]), table
    )
    assert radius.shape == (3, 2)
    assert np.all(np.isfinite(radius[:, 0]))
    assert np.all(np.isnan(radius[:, 1]))


def test_segment_table_validates():
    with pytest.raises(ValueError, match="offsets"):
        segment_table(FURNACE, OFFSETS[:2])
    with pytest.raises(ValueError, match="ordered"):
        segment_table(FURNACE[::-1], OFFSETS)
    with pytest.raises(ValueError, match="shape"):
        evaluate_offset_profile(np.zeros(2), np.zeros(2), np.zeros((1, 4)))


# ---------------------------------------------------------------- known truth, one segment


@pytest.mark.parametrize(
    ("true_seg", "initial"),
    [
        (
            Segment("cylinder", 0.0, 7.2, {"radius": 5.8}),
            Segment("cylinder", 0.0, 7.2, {"radius": 5.86}),
        ),
        (
            Segment("cone", 7.2, 8.3, {"radius_bottom": 5.8, "radius_top": 6.4}),
            Segment("cone", 7.2, 8.3, {"radius_bottom": 5.75, "radius_top": 6.46}),
        ),
    ],
    ids=["cylinder", "cone"],
)
def test_offset_section_surface_known_truth(true_seg, initial):
    rng = np.random.default_rng(2)
    offset = (0.03, -0.02)
    theta, z, r = surface_points(true_seg, offset, 30_000, rng, noise_m=0.003)
    fitted = fit_segment(theta, z, r, initial)
    assert fitted.converged
    assert fitted.segment.type == true_seg.type
    np.testing.assert_allclose(fitted.offset_m, offset, atol=1e-3)
    for key, value in true_seg.params.items():
        assert fitted.segment.params[key] == pytest.approx(value, abs=1e-3)
    assert fitted.rms_m == pytest.approx(0.003, rel=0.05)

    # noiseless points: the fit is exact, evaluate() equals the true ray radius
    theta, z, r = surface_points(true_seg, offset, 5_000, rng)
    surface = NominalSurface.fit(theta, z, r, [initial])
    (exact,) = surface.fitted
    np.testing.assert_allclose(exact.offset_m, offset, atol=1e-9)
    np.testing.assert_allclose(surface.evaluate(theta, z)[0], r, rtol=0, atol=1e-6)
    assert np.max(np.abs(surface.difference(theta, z, r))) < 1e-6
    pick = slice(0, 60)
    truth = ray_truth(true_seg, offset, theta[pick], z[pick])
    np.testing.assert_allclose(surface.evaluate(theta[pick], z[pick])[0], truth, atol=1e-6)


def test_torus_fillet_known_truth_with_inner_structure():
    """A torus fillet tangent to the cylinder below it, noisy, with a cluster of points 0.5 m
    inside the wall (an inner structure) that must not change the fit."""
    rng = np.random.default_rng(3)
    cyl, torus = FURNACE[2], FURNACE[3]
    off = (0.03, -0.02)
    init = [Segment("cylinder", 8.3, 22.05, {"radius": 6.43}), INITIAL[3]]
    parts = [
        surface_points(cyl, off, 20_000, rng, noise_m=0.003, z_range=(18.0, 22.05)),
        surface_points(torus, off, 20_000, rng, noise_m=0.003),
    ]
    theta, z, r = (np.concatenate(v) for v in zip(*parts, strict=True))
    # inner structure: 800 points 0.5 m inside the wall, in a patch spanning both segments
    th_in = rng.uniform(1.0, 1.4, 800)
    z_in = rng.uniform(21.5, 22.6, 800)
    r_in = fitted_truth([cyl, torus], [off, off]).evaluate(th_in, z_in)[0] - 0.5
    clean = NominalSurface.fit(theta, z, r, init)
    dirty = NominalSurface.fit(np.r_[theta, th_in], np.r_[z, z_in], np.r_[r, r_in], init)
    for c, d in zip(clean.fitted, dirty.fitted, strict=True):
        assert c.n_points == d.n_points
        assert c.offset_m == d.offset_m
        assert c.segment == d.segment
    fit_torus = dirty.fitted[1]
    assert fit_torus.converged
    np.testing.assert_allclose(fit_torus.offset_m, off, atol=1e-3)
    # the fitted fillet surface is within 1 mm of the true one over its range
    th_chk = rng.uniform(0, TWO_PI, 2000)
    z_chk = rng.uniform(torus.z_min, torus.z_max, 2000)
    true_r = fitted_truth([torus], [off]).evaluate(th_chk, z_chk)[0]
    assert np.max(np.abs(dirty.evaluate(th_chk, z_chk)[0] - true_r)) < 1e-3
    assert dirty.segments[1].params["sign"] == 1.0

    # noiseless: exact fit; evaluate equals the root-found truth; difference() ~0
    theta, z, r = surface_points(torus, off, 5_000, rng)
    exact = NominalSurface.fit(np.r_[theta, th_in], np.r_[z, z_in], np.r_[r, r_in], [init[1]])
    for key, value in torus.params.items():
        assert exact.segments[0].params[key] == pytest.approx(value, abs=1e-7)
    assert np.max(np.abs(exact.difference(theta, z, r))) < 1e-6
    truth = ray_truth(torus, off, theta[:60], z[:60])
    np.testing.assert_allclose(exact.evaluate(theta[:60], z[:60])[0], truth, atol=1e-6)


def test_inner_half_torus_sign_is_kept():
    """A sign -1 torus (wall on the inner half of the tube: a waist) fits as well."""
    rng = np.random.default_rng(4)
    true = Segment(
        "torus", 10.0, 11.0, {"center_z": 10.5, "center_r": 7.5, "tube_radius": 1.5, "sign": -1.0}
    )
    init = Segment(
        "torus",
        10.0,
        11.0,
        {"center_z": 10.45, "center_r": 7.55, "tube_radius": 1.45, "sign": -1.0},
    )
    off = (-0.02, 0.01)
    theta, z, r = surface_points(true, off, 5_000, rng)
    surface = NominalSurface.fit(theta, z, r, [init])
    assert surface.segments[0].params["sign"] == -1.0
    np.testing.assert_allclose(surface.fitted[0].offset_m, off, atol=1e-9)
    assert np.max(np.abs(surface.difference(theta, z, r))) < 1e-6


# ---------------------------------------------------------------- derivatives, parameters


def test_derivatives_match_central_differences():
    rng = np.random.default_rng(5)
    surface = fitted_truth(FURNACE, OFFSETS)
    theta = rng.uniform(0, TWO_PI, 400)
    # stay a step away from the borders, where the surface may jump
    z = np.concatenate([rng.uniform(s.z_min + 1e-3, s.z_max - 1e-3, 100) for s in FURNACE])
    radius, d_theta, d_z = surface.evaluate(theta, z)
    h = 1e-6
    fd_theta = (surface.evaluate(theta + h, z)[0] - surface.evaluate(theta - h, z)[0]) / (2 * h)
    fd_z = (surface.evaluate(theta, z + h)[0] - surface.evaluate(theta, z - h)[0]) / (2 * h)
    np.testing.assert_allclose(d_theta, fd_theta, rtol=0, atol=2e-7)
    np.testing.assert_allclose(d_z, fd_z, rtol=0, atol=2e-7)
    assert np.max(np.abs(d_theta)) > 0.02  # offsets make R depend on theta
    assert np.max(np.abs(d_z)) > 0.5  # the cone and the fillet slope


def test_params_round_trip_through_json():
    rng = np.random.default_rng(6)
    parts = [
        surface_points(s, o, 3_000, rng, noise_m=0.003)
        for s, o in zip(FURNACE, OFFSETS, strict=True)
    ]
    theta, z, r = (np.concatenate(v) for v in zip(*parts, strict=True))
    surface = NominalSurface.fit(theta, z, r, INITIAL)
    params = surface.to_params()
    text = json.dumps(params, allow_nan=False)
    back = NominalSurface.from_params(json.loads(text))
    th = rng.uniform(0, TWO_PI, 1000)
    zz = rng.uniform(-1.0, 24.0, 1000)
    for got, want in zip(back.evaluate(th, zz), surface.evaluate(th, zz), strict=True):
        np.testing.assert_array_equal(got, want)
    assert back.segments == surface.segments
    assert [d["type"] for d in params["segments"]] == ["cylinder", "cone", "cylinder", "torus"]
    entry = params["segments"][1]
    assert set(entry) >= {"type", "z_min", "z_max", "offset_m", "params", "rms_m", "n_points"}
    assert entry["n_points"] > 2_000
    assert 0.002 < entry["rms_m"] < 0.004
    with pytest.raises(ValueError, match="method"):
        NominalSurface.from_params({**params, "method": "bspline"})


def test_segments_property_is_the_fitted_profile():
    rng = np.random.default_rng(7)
    parts = [surface_points(s, (0.0, 0.0), 3_000, rng) for s in FURNACE]
    theta, z, r = (np.concatenate(v) for v in zip(*parts, strict=True))
    surface = NominalSurface.fit(theta, z, r, INITIAL[::-1])  # any order in
    segs = surface.segments
    assert [s.z_min for s in segs] == [s.z_min for s in FURNACE]
    for got, want in zip(segs, FURNACE, strict=True):
        assert isinstance(got, Segment)
        assert got.type == want.type
        for key, value in want.params.items():
            assert got.params[key] == pytest.approx(value, abs=1e-7)


# ---------------------------------------------------------------- weights (the strips use case)


def test_weighted_fit_bends_toward_the_heavy_strip():
    rng = np.random.default_rng(8)
    seg = Segment("cylinder", 0.0, 5.0, {"radius": 5.8})
    theta = rng.uniform(0, TWO_PI, 20_000)
    z = rng.uniform(0.0, 5.0, 20_000)
    r = 5.8 + 0.08 * np.cos(2 * theta) + 0.05 * np.sin(3 * theta)  # a distorted wall
    strip = (theta > 0.3) & (theta < 0.3 + TWO_PI / 16)
    w = np.where(strip, 100.0, 1.0)
    plain = NominalSurface([fit_segment(theta, z, r, seg)])
    heavy = NominalSurface([fit_segment(theta, z, r, seg, weights=w)])
    rms_plain = np.sqrt(np.mean(plain.difference(theta, z, r)[strip] ** 2))
    rms_heavy = np.sqrt(np.mean(heavy.difference(theta, z, r)[strip] ** 2))
    assert rms_plain > 0.04
    assert rms_heavy < 0.2 * rms_plain
    # and the weights matter only through their ratio
    scaled = fit_segment(theta, z, r, seg, weights=3 * w)
    np.testing.assert_allclose(scaled.offset_m, heavy.fitted[0].offset_m, atol=1e-9)
    with pytest.raises(ValueError, match="non-negative"):
        fit_segment(theta, z, r, seg, weights=-w)
    with pytest.raises(ValueError, match="shape"):
        fit_segment(theta, z, r, seg, weights=w[:-1])


# ---------------------------------------------------------------- the whole furnace


def test_furnace_profile_noiseless_residuals():
    rng = np.random.default_rng(9)
    counts = [20_000, 6_000, 30_000, 6_000]
    parts = [surface_points(s, o, n, rng) for s, o, n in zip(FURNACE, OFFSETS, counts, strict=True)]
    theta, z, r = (np.concatenate(v) for v in zip(*parts, strict=True))
    surface = NominalSurface.fit(theta, z, r, INITIAL)
    for f, off in zip(surface.fitted, OFFSETS, strict=True):
        assert f.converged
        assert f.rms_m < 5e-4
        np.testing.assert_allclose(f.offset_m, off, atol=1e-6)
    idx = segment_index(surface.segments, z)
    d = surface.difference(theta, z, r)
    for k in range(4):
        assert np.sqrt(np.mean(d[idx == k] ** 2)) < 5e-4


# ---------------------------------------------------------------- point selection


def test_select_segment_points_against_naive_loop():
    rng = np.random.default_rng(10)
    seg = Segment("cone", 1.0, 3.0, {"radius_bottom": 5.0, "radius_top": 5.5})
    n = 1_013
    z = rng.uniform(0.5, 3.5, n)
    r = seg.radius(z)[0] + rng.uniform(-0.6, 0.6, n)
    theta = rng.uniform(0, TWO_PI, n)
    r[::97] = np.nan
    for trim, cap in [(0.0, 10_000), (0.05, 10_000), (1.0, 137)]:
        got = select_segment_points(theta, z, r, seg, outlier_m=0.3, trim_m=trim, max_points=cap)
        t = min(trim, 0.2)
        keep = []
        for i in range(n):
            rho = 5.0 + 0.25 * (z[i] - 1.0)
            if 1.0 + t <= z[i] < 3.0 - t and math.isfinite(r[i]) and abs(r[i] - rho) <= 0.3:
                keep.append(i)
        step = math.ceil(len(keep) / cap)
        np.testing.assert_array_equal(got, keep[::step])
        assert got.size <= cap


def test_max_points_cap_subsamples_deterministically():
    rng = np.random.default_rng(11)
    seg = FURNACE[0]
    theta, z, r = surface_points(seg, OFFSETS[0], 10_001, rng, noise_m=0.003)
    a = fit_segment(theta, z, r, INITIAL[0], max_points=3_000)
    b = fit_segment(theta, z, r, INITIAL[0], max_points=3_000)
    assert a == b
    assert a.n_points <= 3_000
    np.testing.assert_allclose(a.offset_m, OFFSETS[0], atol=1e-3)


def test_too_few_points_keep_the_initial_segment(caplog):
    seg = INITIAL[1]
    theta = np.linspace(0, 1, 10)
    z = np.full(10, 7.5)
    r = seg.radius(z)[0]
    fitted = fit_segment(theta, z, r, seg)
    assert not fitted.converged
    assert fitted.segment == seg
    assert fitted.offset_m == (0.0, 0.0)
    assert fitted.n_points == 10
    assert math.isnan(fitted.rms_m)
    assert "keeping its initial surface" in caplog.text
    assert json.dumps(fitted.to_dict(), allow_nan=False)


def test_fit_rejects_mismatched_arrays():
    with pytest.raises(ValueError, match="equal length"):
        NominalSurface.fit(np.zeros(3), np.zeros(3), np.zeros(2), INITIAL)


@pytest.mark.parametrize("k", [0, 1, 3])
def test_model_jacobians_match_central_differences(k):
    """The analytic Jacobians handed to LM against central differences of the residuals."""
    from furnace_wall.tasks.surfaces.nominal import _SectionModel, _TorusModel

    rng = np.random.default_rng(12)
    seg = FURNACE[k]
    theta, z, r = surface_points(seg, OFFSETS[k], 200, rng, noise_m=0.05)
    x, y = r * np.cos(theta), r * np.sin(theta)
    model = (_TorusModel if seg.type == "torus" else _SectionModel)(INITIAL[k], x, y, z)
    p0 = model.initial() * (1.0 + rng.uniform(-1e-3, 1e-3, model.initial().size))
    p0[0] += 0.01
    jac = model.jacobian(p0)
    for j in range(p0.size):
        h = 1e-6 * max(1.0, abs(p0[j]))
        dp = np.zeros_like(p0)
        dp[j] = h
        fd = (model.residuals(p0 + dp) - model.residuals(p0 - dp)) / (2 * h)
        np.testing.assert_allclose(jac[:, j], fd, rtol=1e-6, atol=1e-8)


def test_sincos_matches_libm_to_rounding():
    """The kernels' own sin/cos (fdlibm polynomials after a reduction by pi/2) against math."""
    from numba import njit

    from furnace_wall.tasks.surfaces.revolution import sincos

    @njit
    def both(theta, s_out, c_out):
        for i in range(theta.size):
            s_out[i], c_out[i] = sincos(theta[i])

    k = np.arange(-8, 9)
    theta = np.concatenate([
        np.random.default_rng(7).uniform(0.0, TWO_PI, 20_001),
        np.linspace(-40.0, 40.0, 8_003),
        k * (np.pi / 4), np.nextafter(k * (np.pi / 4), np.inf), [np.nextafter(TWO_PI, 0.0), 0.0],
    ])
    s = np.empty_like(theta)
    c = np.empty_like(theta)
    both(theta, s, c)
    want_s = np.array([math.sin(t) for t in theta])
    want_c = np.array([math.cos(t) for t in theta])
    assert np.max(np.abs(s - want_s)) <= 4.5e-16
    assert np.max(np.abs(c - want_c)) <= 4.5e-16


def test_fused_difference_is_the_base_formula():
    """``NominalSurface.difference`` (one fused kernel) against the interface's formula from
    ``evaluate``: every segment kind, heights past the profile, angles outside [0, 2 pi), NaN
    inputs and rays that miss; 1003 points (no block size divides it)."""
    rng = np.random.default_rng(11)
    surface = NominalSurface([FittedSegment(s, o, 0.0, 1, True) for s, o in zip(FURNACE, OFFSETS,
                                                                                  strict=True)])
    n = 1003
    z = rng.uniform(-2.0, 24.0, n)
    theta = rng.uniform(-1.0, 7.5, n)
    r = surface.evaluate(theta, z)[0] + rng.normal(0.0, 0.05, n)
    theta[::97] = np.nan
    z[5::101] = np.nan
    r[7::89] = np.nan
    got = fused_against_base_difference(surface, theta, z, r, atol=1e-14)
    assert np.isnan(got).sum() > 25
    # a ray that misses (the map axis outside the offset surface) is NaN, as evaluate's
    miss = NominalSurface([FittedSegment(Segment("cylinder", 0.0, 1.0, {"radius": 1.0}),
                                         (0.0, 2.0), 0.0, 1, True)])
    assert np.isnan(miss.difference(np.array([0.0]), np.array([0.5]), np.array([1.0])))[0]


def test_difference_in_runs_is_the_difference_point_by_point():
    """Scan columns climb the wall, so the kernel takes runs of points of one segment in a
    vectorised loop per kind: columns sorted by z (runs of every length around the point-by-point
    cut-off, broken by NaN and by angles outside [0, 2 pi)) give bit for bit the values of the
    same points shuffled (runs of a point or two) and the interface's formula."""
    rng = np.random.default_rng(5)
    surface = NominalSurface([FittedSegment(s, o, 0.0, 1, True) for s, o in zip(FURNACE, OFFSETS,
                                                                                  strict=True)])
    assert {s.type for s in FURNACE} == {"cylinder", "cone", "torus"}
    columns = []
    for n in (1, 3, 15, 16, 17, 40, 400, 2000):
        z = np.sort(rng.uniform(-2.0, 24.0, n))
        theta = np.full(n, rng.uniform(-1.0, 7.5))
        theta[rng.random(n) < 0.05] += 2 * np.pi  # the same ray, outside [0, 2 pi)
        columns.append((theta, z))
    theta = np.concatenate([c[0] for c in columns])
    z = np.concatenate([c[1] for c in columns])
    r = surface.evaluate(theta, z)[0] + rng.normal(0.0, 0.05, z.size)
    theta[::211] = np.nan
    z[50::307] = np.nan
    got = fused_against_base_difference(surface, theta, z, r, atol=1e-14)
    assert np.isfinite(got).sum() > 0.9 * z.size
    perm = rng.permutation(z.size)
    shuffled = np.empty_like(got)
    shuffled[perm] = surface.difference(theta[perm], z[perm], r[perm])
    np.testing.assert_array_equal(got.view(np.int64), shuffled.view(np.int64))
