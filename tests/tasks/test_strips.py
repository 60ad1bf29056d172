"""Tests of the ``strips`` reference surface: strip layout, eq. 3 blend, seam, fit, parameters."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from furnace_wall.tasks.profile import Segment
from furnace_wall.tasks.simulate.presets import paper_model
from furnace_wall.tasks.simulate.wall import deterioration_radius, patch_masks
from furnace_wall.tasks.surfaces import surface_class
from furnace_wall.tasks.surfaces.nominal import FittedSegment, NominalSurface
from furnace_wall.tasks.surfaces.strips import StripSurface, blend_weights, strip_centers, strip_members

TWO_PI = 2.0 * np.pi


# ---------------------------------------------------------------------------------------------
# a hand-made strip surface: K strips, each a cylinder, cone and torus with its own parameters


def _strip_row(k: int, n_strips: int) -> list[FittedSegment]:
    """Strip k's segments: parameters and axis offsets that differ from strip to strip."""
    ph = TWO_PI * k / n_strips
    d = 0.02 * math.sin(3.0 * ph + 0.4)
    off = (0.03 * math.cos(ph) - 0.01, 0.025 * math.sin(2.0 * ph) + 0.005)
    return [
        FittedSegment(Segment("cylinder", 0.0, 4.0, {"radius": 5.0 + d}), off, 0.003, 100, True),
        FittedSegment(
            Segment("cone", 4.0, 6.0, {"radius_bottom": 5.0 + d, "radius_top": 5.6 - d}),
            (off[0] + 0.01, off[1]), 0.003, 100, True,
        ),
        FittedSegment(
            Segment("torus", 6.0, 7.0,
                    {"center_z": 6.0, "center_r": 4.3 - d, "tube_radius": 1.3 + d, "sign": 1.0}),
            (off[0], off[1] - 0.01), 0.003, 100, True,
        ),
    ]


def make_surface(n_strips: int = 5, overlap: float = 1.0) -> StripSurface:
    return StripSurface([_strip_row(k, n_strips) for k in range(n_strips)], overlap=overlap)


def strip_nominal(surface: StripSurface, k: int) -> NominalSurface:
    """Strip k's own surface alone (evaluated by nominal's code, not the strips kernel)."""
    return NominalSurface(surface.fitted[k])


def naive_eq3(surface: StripSurface, theta: np.ndarray, z: np.ndarray,
              r: np.ndarray) -> np.ndarray:
    """Paper eq. 3 point by point: find the strips containing theta by their borders, then blend
    delta = (l_a delta_b + l_b delta_a) / (l_a + l_b)."""
    n = surface.n_strips
    pitch = TWO_PI / n
    half = 0.5 * (1.0 + surface.overlap) * pitch
    centres = [(k + 0.5) * pitch for k in range(n)]
    own = [strip_nominal(surface, k) for k in range(n)]
    out = np.empty(theta.size)
    for i in range(theta.size):
        t = float(theta[i])
        members = []
        for k, c in enumerate(centres):
            d = (t - c + math.pi) % TWO_PI - math.pi
            if abs(d) <= half:
                members.append((k, d))
        deltas = {k: float(own[k].difference(np.array([t]), z[i:i + 1], r[i:i + 1])[0])
                  for k, _ in members}
        if len(members) == 1:
            out[i] = deltas[members[0][0]]
            continue
        assert len(members) == 2
        # a: the strip whose centre lies below theta (d >= 0), b the one above
        (ka, da), (kb, db) = sorted(members, key=lambda m: -m[1])
        assert da >= 0.0 >= db
        l_a = half + db      # from b's lower edge (the overlap's border on a's side)
        l_b = half - da      # from a's upper edge (the overlap's border on b's side)
        out[i] = (l_a * deltas[kb] + l_b * deltas[ka]) / (l_a + l_b)
    return out


def random_points(rng: np.random.Generator, n: int) -> tuple[np.ndarray, ...]:
    theta = rng.uniform(0.0, TWO_PI, n)
    z = rng.uniform(0.0, 7.0, n)
    r = 5.2 + rng.uniform(-0.4, 0.4, n)
    return theta, z, r


# ---------------------------------------------------------------------------------------------
# layout and weights


@pytest.mark.parametrize(("n_strips", "overlap"), [(16, 1.0), (7, 1.0), (5, 0.6), (3, 0.25)])
def test_blend_weights_are_eq3_and_a_partition_of_unity(n_strips: int, overlap: float) -> None:
    rng = np.random.default_rng(1)
    theta = rng.uniform(-1.0, TWO_PI + 1.0, 2_001)
    a, b, w_b, dw = blend_weights(theta, n_strips, overlap)
    pitch = TWO_PI / n_strips
    half = 0.5 * (1.0 + overlap) * pitch
    for i in range(theta.size):
        t = theta[i] % TWO_PI
        inside = [k for k in range(n_strips)
                  if abs((t - (k + 0.5) * pitch + math.pi) % TWO_PI - math.pi) <= half]
        assert a[i] in inside or w_b[i] == 1.0
        assert b[i] in inside or w_b[i] == 0.0
        assert b[i] == (a[i] + 1) % n_strips
        if 0.0 < w_b[i] < 1.0:
            assert sorted(inside) == sorted([a[i], b[i]])
            c_b = (b[i] + 0.5) * pitch
            l_a = half - abs((t - c_b + math.pi) % TWO_PI - math.pi)   # from b's edge
            assert w_b[i] == pytest.approx(l_a / (overlap * pitch), abs=1e-9)
            assert dw[i] == pytest.approx(1.0 / (overlap * pitch))
        else:
            assert dw[i] == 0.0
    # the weights are continuous and periodic: sample densely across 0
    fine = np.linspace(-0.3, 0.3, 60_001)
    _, bf, wf, _ = blend_weights(fine, n_strips, overlap)
    wk = np.where(bf == 0, wf, 0.0) + np.where((bf - 1) % n_strips == 0, 1.0 - wf, 0.0)
    assert np.max(np.abs(np.diff(wk))) < 2.0 * (fine[1] - fine[0]) / (overlap * pitch)


def test_every_theta_lies_in_two_strips_by_default() -> None:
    theta = np.random.default_rng(2).uniform(0.0, TWO_PI, 5_000)
    count = sum(strip_members(theta, 16, 1.0, k).astype(int) for k in range(16))
    assert np.all(count == 2)
    assert np.allclose(strip_centers(16), (np.arange(16) + 0.5) * TWO_PI / 16)
    # strip 0 wraps across theta = 0: it holds points just below 2 pi
    assert strip_members(np.array([TWO_PI - 0.01, 0.01, TWO_PI / 16 + 0.01]), 16, 1.0, 0).all()


# ---------------------------------------------------------------------------------------------
# blend, seam, derivatives


@pytest.mark.parametrize("overlap", [1.0, 0.6])
def test_centre_of_a_strip_gives_its_own_surface(overlap: float) -> None:
    surf = make_surface(5, overlap)
    rng = np.random.default_rng(3)
    for k, c in enumerate(strip_centers(5)):
        z = rng.uniform(0.0, 7.0, 37)
        theta = np.full(z.size, c)
        r = 5.2 + rng.uniform(-0.3, 0.3, z.size)
        own = strip_nominal(surf, k)
        np.testing.assert_allclose(surf.difference(theta, z, r),
                                   own.difference(theta, z, r), rtol=0, atol=1e-12)
        for got, want in zip(surf.evaluate(theta, z), own.evaluate(theta, z), strict=True):
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-10)


@pytest.mark.parametrize(("n_strips", "overlap"), [(5, 1.0), (5, 0.6), (16, 1.0)])
def test_difference_is_the_eq3_blend(n_strips: int, overlap: float) -> None:
    surf = StripSurface([_strip_row(k, n_strips) for k in range(n_strips)], overlap=overlap)
    theta, z, r = random_points(np.random.default_rng(4), 401)
    np.testing.assert_allclose(surf.difference(theta, z, r), naive_eq3(surf, theta, z, r),
                               rtol=0, atol=1e-12)
    # the strips really disagree, so the blend is being tested
    d0 = strip_nominal(surf, 0).difference(theta, z, r)
    d1 = strip_nominal(surf, 1).difference(theta, z, r)
    assert np.max(np.abs(d0 - d1)) > 0.01


def test_evaluate_agrees_with_difference_to_first_order() -> None:
    surf = make_surface(5)
    theta, z, r = random_points(np.random.default_rng(5), 2_000)
    radius, d_theta, d_z = surf.evaluate(theta, z)
    rr = radius + np.random.default_rng(6).uniform(-0.1, 0.1, theta.size)
    via_r = (rr - radius) / np.sqrt(1.0 + (d_theta / radius) ** 2 + d_z**2)
    blended = surf.difference(theta, z, rr)
    # the strips disagree by up to ~5 cm in R and by ~0.1 in slope; 10 cm off the surface the
    # two blends differ by second-order terms only (sub-millimetre), least on the cylinder
    assert np.max(np.abs(via_r - blended)) < 5e-4
    assert np.max(np.abs(via_r - blended)[z < 4.0]) < 1e-4
    # R is the blend of the strips' R with the eq. 3 weights
    a, b, w_b, _ = blend_weights(theta, 5, 1.0)
    ra = np.array([strip_nominal(surf, k).evaluate(theta[i:i + 1], z[i:i + 1])[0][0]
                   for i, k in enumerate(a)])
    rb = np.array([strip_nominal(surf, k).evaluate(theta[i:i + 1], z[i:i + 1])[0][0]
                   for i, k in enumerate(b)])
    np.testing.assert_allclose(radius, (1.0 - w_b) * ra + w_b * rb, rtol=0, atol=1e-10)


@pytest.mark.parametrize("overlap", [1.0, 0.6])
def test_no_seam_at_theta_zero(overlap: float) -> None:
    surf = make_surface(5, overlap)
    z = np.linspace(0.05, 6.95, 23)
    r = np.full(z.size, 5.25)
    eps = 1e-9
    below = np.full(z.size, TWO_PI - eps)
    above = np.full(z.size, eps)
    np.testing.assert_allclose(surf.difference(below, z, r), surf.difference(above, z, r),
                               rtol=0, atol=1e-9)
    for lo, hi in zip(surf.evaluate(below, z), surf.evaluate(above, z), strict=True):
        np.testing.assert_allclose(lo, hi, rtol=0, atol=1e-7)
    # negative angles and angles past 2 pi wrap
    t = np.random.default_rng(7).uniform(0.0, TWO_PI, z.size)
    np.testing.assert_allclose(surf.difference(t - TWO_PI, z, r), surf.difference(t, z, r),
                               rtol=0, atol=1e-12)
    np.testing.assert_allclose(surf.evaluate(t + TWO_PI, z)[0], surf.evaluate(t, z)[0],
                               rtol=0, atol=1e-12)


def test_strip_differences_really_jump_without_the_blend() -> None:
    """Guard for the seam test: the strips on either side of theta = 0 differ there."""
    surf = make_surface(5)
    z = np.linspace(0.05, 6.95, 23)
    r = np.full(z.size, 5.25)
    th = np.full(z.size, 1e-9)
    gap = strip_nominal(surf, 4).difference(th, z, r) - strip_nominal(surf, 0).difference(th, z, r)
    assert np.max(np.abs(gap)) > 0.005


@pytest.mark.parametrize("overlap", [1.0, 0.6])
def test_derivatives_match_finite_differences(overlap: float) -> None:
    n_strips = 5
    surf = make_surface(n_strips, overlap)
    rng = np.random.default_rng(8)
    theta = rng.uniform(0.0, TWO_PI, 300)
    z = rng.uniform(0.0, 7.0, 300)
    # keep clear of the weights' kinks (overlap ends), the segment borders and the torus pole
    pitch = TWO_PI / n_strips
    t = np.mod(theta / pitch - 0.5, 1.0)
    kinks = np.array([0.5 * (1.0 - overlap), 0.5 * (1.0 + overlap), 0.0, 1.0])
    ok = np.min(np.abs(t[:, None] - kinks[None, :]), axis=1) > 1e-3
    ok &= np.min(np.abs(z[:, None] - np.array([4.0, 6.0, 7.0])[None, :]), axis=1) > 1e-3
    theta, z = theta[ok], z[ok]
    radius, d_theta, d_z = surf.evaluate(theta, z)
    h = 1e-6
    fd_theta = (surf.evaluate(theta + h, z)[0] - surf.evaluate(theta - h, z)[0]) / (2 * h)
    fd_z = (surf.evaluate(theta, z + h)[0] - surf.evaluate(theta, z - h)[0]) / (2 * h)
    np.testing.assert_allclose(d_theta, fd_theta, rtol=0, atol=1e-6)
    np.testing.assert_allclose(d_z, fd_z, rtol=0, atol=1e-6)
    # the weights' own derivative matters: without it dR/dtheta would be off by cm per radian
    a, b, w_b, _ = blend_weights(theta, n_strips, overlap)
    ra = np.array([strip_nominal(surf, k).evaluate(theta[i:i + 1], z[i:i + 1])[1][0]
                   for i, k in enumerate(a)])
    rb = np.array([strip_nominal(surf, k).evaluate(theta[i:i + 1], z[i:i + 1])[1][0]
                   for i, k in enumerate(b)])
    assert np.max(np.abs((1 - w_b) * ra + w_b * rb - fd_theta)) > 1e-3


def test_nan_inputs_give_nan() -> None:
    surf = make_surface(5)
    theta = np.array([np.nan, 1.0, 1.0])
    z = np.array([1.0, np.nan, 1.0])
    r = np.array([5.0, 5.0, np.nan])
    d = surf.difference(theta, z, r)
    assert np.isnan(d).all()
    radius, d_theta, d_z = surf.evaluate(theta, z)
    assert np.isnan(radius[:2]).all()
    assert np.isnan(d_theta[:2]).all()
    assert np.isnan(d_z[:2]).all()
    assert np.isfinite(radius[2])


def test_difference_broadcasts_and_keeps_shape() -> None:
    surf = make_surface(5)
    theta = np.linspace(0.0, TWO_PI, 12).reshape(3, 4)
    d = surf.difference(theta, 2.0, 5.1)
    assert d.shape == (3, 4)
    np.testing.assert_allclose(d.ravel(), surf.difference(theta.ravel(), np.full(12, 2.0),
                                                          np.full(12, 5.1)), rtol=0, atol=0)


# ---------------------------------------------------------------------------------------------
# parameters


def test_params_json_round_trip_gives_identical_difference() -> None:
    surf = make_surface(5, 0.6)
    params = json.loads(json.dumps(surf.to_params()))
    assert (params["method"], params["strips"], params["overlap"]) == ("strips", 5, 0.6)
    assert [len(row) for row in params["surfaces"]] == [3] * 5
    back = surface_class("strips").from_params(params)
    theta, z, r = random_points(np.random.default_rng(9), 1_000)
    assert np.array_equal(back.difference(theta, z, r), surf.difference(theta, z, r))
    for x, y in zip(back.evaluate(theta, z), surf.evaluate(theta, z), strict=True):
        assert np.array_equal(x, y)


def test_bad_layouts_and_params_are_rejected() -> None:
    with pytest.raises(ValueError, match="strips"):
        StripSurface([_strip_row(0, 1)])
    with pytest.raises(ValueError, match="overlap"):
        make_surface(5, 1.5)
    with pytest.raises(ValueError, match="overlap"):
        make_surface(5, 0.0)
    with pytest.raises(ValueError, match="segments"):
        StripSurface([_strip_row(0, 3), _strip_row(1, 3)[:2], _strip_row(2, 3)])
    with pytest.raises(ValueError, match="nominal"):
        StripSurface.from_params({"method": "nominal", "surfaces": []})
    theta, z, r = random_points(np.random.default_rng(10), 200)
    segs = [Segment("cylinder", 0.0, 7.0, {"radius": 5.2})]
    with pytest.raises(ValueError, match="weight"):
        StripSurface.fit(theta, z, r, segs, weight=0.5)
    with pytest.raises(ValueError, match="others_stride"):
        StripSurface.fit(theta, z, r, segs, others_stride=0)


# ---------------------------------------------------------------------------------------------
# fitting


def offset_wall(rng: np.random.Generator, n: int, noise_m: float) -> tuple[np.ndarray, ...]:
    """An undistorted cylinder + cone about an axis offset from the map axis, in map (theta, z, r),
    built from the surface's own parametrisation with noise along the normal."""
    a, b = 0.04, -0.025
    z = rng.uniform(0.0, 6.0, n)
    phi = rng.uniform(0.0, TWO_PI, n)
    cone = z >= 4.0
    rho = np.where(cone, 3.0 + 0.25 * (z - 4.0), 3.0)
    slope = np.where(cone, 0.25, 0.0)
    e = rng.normal(0.0, noise_m, n)
    norm = np.sqrt(1.0 + slope**2)
    rr = rho + e / norm
    zz = z - e * slope / norm
    x = a + rr * np.cos(phi)
    y = b + rr * np.sin(phi)
    return np.mod(np.arctan2(y, x), TWO_PI), zz, np.hypot(x, y), (a, b)


def test_fit_recovers_an_offset_wall_in_every_strip() -> None:
    rng = np.random.default_rng(11)
    theta, z, r, (a, b) = offset_wall(rng, 120_000, 0.002)
    initial = [Segment("cylinder", 0.0, 4.0, {"radius": 3.03}),
               Segment("cone", 4.0, 6.0, {"radius_bottom": 2.98, "radius_top": 3.52})]
    surf = StripSurface.fit(theta, z, r, initial, strips=7, max_points=40_000)
    assert surf.n_strips == 7
    for row in surf.fitted:
        cyl, cone = row
        assert cyl.converged
        assert cone.converged
        assert cyl.offset_m == pytest.approx((a, b), abs=1.5e-3)
        assert cone.offset_m == pytest.approx((a, b), abs=3e-3)
        assert cyl.segment.params["radius"] == pytest.approx(3.0, abs=1.5e-3)
        assert cone.segment.params["radius_bottom"] == pytest.approx(3.0, abs=3e-3)
        assert cone.segment.params["radius_top"] == pytest.approx(3.5, abs=3e-3)
    d = surf.difference(theta, z, r)
    assert np.sqrt(np.mean(d**2)) == pytest.approx(0.002, rel=0.1)


def paper_wall(distortion, seed: int = 0) -> tuple[np.ndarray, ...]:
    """The paper's test wall (500 x 500 grid, 3 mm noise on each coordinate, the preset's 18
    patches) with a given distortion(theta, z) in metres."""
    model = paper_model("paper-none")
    n = 500
    th = (np.arange(n) + 0.5) * (TWO_PI / n)
    zz = (np.arange(n) + 0.5) * (10.0 / n)
    t, z = np.meshgrid(th, zz, indexing="ij")
    radius = 10.0 / TWO_PI + distortion(t, z) + deterioration_radius(t, z, model)
    xyz = np.stack([radius * np.cos(t), radius * np.sin(t), z], axis=-1).reshape(-1, 3)
    xyz += 0.003 * np.random.default_rng(seed).standard_normal(xyz.shape)
    theta = np.mod(np.arctan2(xyz[:, 1], xyz[:, 0]), TWO_PI)
    r = np.hypot(xyz[:, 0], xyz[:, 1])
    index, core = patch_masks(theta, xyz[:, 2], model)
    return theta, xyz[:, 2], r, model, index, core


def healthy_rms(surface, theta, z, r, index) -> float:
    d = surface.difference(theta, z, r)
    return float(np.sqrt(np.mean(d[index < 0] ** 2)))


@pytest.fixture(scope="module")
def around_small():
    """The paper's 10 cm distortion, as a strip can follow it: 0.10 sin(2 theta), the same
    along the height."""
    theta, z, r, model, index, core = paper_wall(lambda t, z: 0.10 * np.sin(2.0 * t))
    segs = list(model.segments)
    return (theta, z, r, model, index, core, NominalSurface.fit(theta, z, r, segs),
            StripSurface.fit(theta, z, r, segs))


def test_strips_follow_a_small_distortion_and_deep_patches_stand_out(around_small) -> None:
    theta, z, r, model, index, core, nominal, strips = around_small
    rms_nominal = healthy_rms(nominal, theta, z, r, index)
    rms_strips = healthy_rms(strips, theta, z, r, index)
    assert rms_nominal > 0.06                      # the distortion, 0.10 / sqrt(2)
    assert rms_strips < 0.15 * rms_nominal
    assert rms_strips < 0.012
    d = strips.difference(theta, z, r)
    healthy = np.abs(d[index < 0])
    assert np.quantile(healthy, 0.99) < 0.025
    # every patch 5 cm deep or more: its core's median difference has the right sign and is
    # within 2 cm of the depth, beyond the healthy wall's 99th percentile
    for k, p in enumerate(model.patches):
        if p.depth_m < 0.05:
            continue
        med = float(np.median(d[core & (index == k)]))
        assert med * p.sign > np.quantile(healthy, 0.99)
        assert abs(med - p.sign * p.depth_m) < 0.02


def test_strips_fail_on_a_large_distortion(around_small) -> None:
    """The paper's finding (Table 3): strips fail at 50 cm amplitude."""
    theta, z, r, *_ = around_small
    small = healthy_rms(around_small[7], theta, z, r, around_small[4])
    theta, z, r, model, index, _core = paper_wall(lambda t, z: 0.50 * np.sin(2.0 * t), seed=1)
    strips = StripSurface.fit(theta, z, r, list(model.segments))
    large = healthy_rms(strips, theta, z, r, index)
    assert large > 5.0 * small
    assert large > 0.05                            # deeper than the repair depth: failed


def test_strips_cannot_follow_a_distortion_along_the_segment_height() -> None:
    """The simulator's paper-small distortion, 0.10 sin(2 pi z / 6.6) sin(2 theta), over one
    10 m cylinder: a strip is one cylinder over the whole height, so the variation along z
    stays in the residuals (the honest limitation: strips have no freedom along a segment)."""
    theta, z, r, model, index, _core = paper_wall(
        lambda t, z: 0.10 * np.sin(TWO_PI * z / 6.6) * np.sin(2.0 * t), seed=2)
    segs = list(model.segments)
    rms_nominal = healthy_rms(NominalSurface.fit(theta, z, r, segs), theta, z, r, index)
    rms_strips = healthy_rms(StripSurface.fit(theta, z, r, segs), theta, z, r, index)
    # predicted: 0.10 * rms(sin 2 theta) * rms(g - mean g), g = sin(2 pi z / 6.6) on [0, 10]
    g = np.sin(TWO_PI * np.linspace(0.0, 10.0, 100_001) / 6.6)
    predicted = 0.10 * math.sqrt(0.5) * float(np.std(g))
    assert rms_strips < rms_nominal
    assert rms_strips == pytest.approx(predicted, rel=0.1)
