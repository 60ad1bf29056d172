"""Tests of the furnace simulator (furnace_wall.tasks.simulate): the wall model, the ray caster, the presets."""

from __future__ import annotations

import json

import numba
import numpy as np
import pytest

from furnace_wall.tasks.frame import AxisFrame
from furnace_wall.tasks.profile import profile_radius, segments_from_dicts
from furnace_wall.tasks.simulate import (
    CORE_FRACTION,
    HIT_NAMES,
    PRESETS,
    Distortion,
    DistortionTerm,
    Patch,
    WallModel,
    distortion_radius,
    patch_area_volume,
    patch_masks,
    simulate,
    true_deterioration,
    wall_radius,
    wall_radius_jit,
)
from furnace_wall.tasks.simulate.wall import _distorted_walls

FURNACE_POINTS = 200_000
MISS_KIND, WALL, FLOOR, PIPE, PLATFORM = (
    HIT_NAMES.index(k) for k in ("missing", "wall", "floor", "pipe", "platform"))

# analytic footprint area and volume fractions of width * height (* depth) for the rounded
# rectangle with a raised-cosine taper over the outer 40 % of each half-size
AREA_FRACTION = 1.0 - 0.16 * (1.0 - np.pi / 4.0)
VOLUME_FRACTION = 0.36 + 2 * 0.6 * 0.4 * 0.5 + 0.16 * (np.pi / 2) * (0.25 - 1.0 / np.pi**2)


@pytest.fixture(scope="module")
def furnace():
    sim = simulate("furnace", seed=7, points=FURNACE_POINTS)
    return sim, list(sim.scans())


def _world(scan):
    return scan.xyz @ scan.matrix[:3, :3] + scan.matrix[3, :3]


def _directions(truth, shape):
    """Scanner-frame unit directions (columns, rows, 3) of the grid in truth.json."""
    g = truth["grid"]
    az = g["azimuth_start_rad"] + g["azimuth_step_rad"] * np.arange(shape[0])
    ze = g["zenith_start_rad"] + g["zenith_step_rad"] * np.arange(shape[1])
    a, z = np.meshgrid(az, ze, indexing="ij")
    return np.stack([np.sin(z) * np.cos(a), np.sin(z) * np.sin(a), np.cos(z)], axis=-1)


# ---------------------------------------------------------------------------------------------
# paper presets


@pytest.mark.parametrize("preset", ["paper-none", "paper-small", "paper-large"])
def test_paper_preset_grid_patches_and_distortion(preset):
    sim = simulate(preset, seed=1)
    t = sim.truth
    amp = {"paper-none": 0.0, "paper-small": 0.10, "paper-large": 0.50}[preset]
    assert sim.n_scans == 1
    assert t["grid"]["columns"] == t["grid"]["rows"] == 500
    [seg] = t["segments"]
    assert seg["type"] == "cylinder"
    assert seg["radius"] == pytest.approx(10 / (2 * np.pi))
    assert seg["z_max"] - seg["z_min"] == pytest.approx(10.0)
    terms = t["distortion"]["terms"]
    if amp == 0:
        assert terms == []
    else:
        [term] = terms
        assert term["amplitude_m"] == amp
        assert term["waves_theta"] == 2
        assert term["wavelength_z_m"] == 6.6
        assert "rounded" in t["distortion"]["description"]
    # the distortion reaches its amplitude on the wall
    th, z = np.meshgrid(np.linspace(0, 2 * np.pi, 201), np.linspace(0, 10, 201))
    assert np.max(np.abs(distortion_radius(th, z, WallModel.from_truth(t).distortion))) == \
        pytest.approx(amp, rel=1e-3, abs=1e-12)

    for kind, sign in (("wearing", 1), ("scaffolding", -1)):
        ps = sorted((p for p in t["patches"] if p["kind"] == kind), key=lambda p: p["theta_rad"])
        assert len(ps) == 9
        assert [round(p["depth_m"] * 100) for p in ps] == list(range(1, 10))
        assert all(p["sign"] == sign and p["width_m"] == p["height_m"] == 0.3 for p in ps)
        assert len({p["z_m"] for p in ps}) == 1                     # one band of height
        s = np.array([p["theta_rad"] for p in ps]) * seg["radius"]
        assert s[0] - 0.15 > 0.5
        assert 10.0 - (s[-1] + 0.15) > 0.5
        assert np.all(np.diff(s) > 0.3)                              # no overlap
    assert {p["z_m"] for p in t["patches"] if p["sign"] > 0} != \
        {p["z_m"] for p in t["patches"] if p["sign"] < 0}

    [scan] = list(sim.scans())
    assert scan.xyz.shape == (500, 500, 3)
    assert scan.intensity.shape == (500, 500)
    assert scan.intensity.dtype == np.float32
    assert np.array_equal(scan.matrix, np.eye(4))
    assert np.all(np.isfinite(scan.xyz))
    assert np.all((scan.intensity >= 0) & (scan.intensity <= 1))
    theta, zz, r = AxisFrame.from_dict(t["axis"]).to_cylindrical(scan.xyz)
    # columns step theta, rows step z, on the grid of cell centres
    col_theta = (np.arange(500) + 0.5) * 2 * np.pi / 500
    dth = np.angle(np.exp(1j * (theta - col_theta[:, None])))
    assert np.abs(dth).max() < 5 * 0.003 * 3 / seg["radius"]
    assert np.abs(zz - (np.arange(500) + 0.5) * 10 / 500).max() < 5 * 0.003 * 3
    res = r - wall_radius(theta, zz, t)
    # the radial part of 3 mm coordinate noise, plus the tangential noise times the wall slope
    slope = amp * np.hypot(2 / seg["radius"], 2 * np.pi / 6.6)
    assert 0.0027 < res.std() < 0.0031 * np.sqrt(1 + slope**2)
    assert abs(res.mean()) < 3e-4


def test_paper_deterioration_at_centres_edges_and_far():
    t = simulate("paper-small").truth
    th = np.array([p["theta_rad"] for p in t["patches"]])
    z = np.array([p["z_m"] for p in t["patches"]])
    signed = np.array([p["sign"] * p["depth_m"] for p in t["patches"]])
    assert np.allclose(true_deterioration(th, z, t), signed, rtol=0, atol=1e-15)
    index, core = patch_masks(th, z, t)
    assert np.array_equal(index, [p["id"] for p in t["patches"]])
    assert core.all()
    radius = t["segments"][0]["radius"]
    half = 0.5 * t["patches"][0]["width_m"]
    assert all(p["width_m"] == p["height_m"] == 2 * half for p in t["patches"])
    # 0.8 of the half-width: in the footprint and the taper, out of the core
    edge = th + 0.8 * half / radius
    d_edge = true_deterioration(edge, z, t)
    assert np.all(np.abs(d_edge) < np.abs(signed))
    assert np.all(d_edge * signed > 0)
    index, core = patch_masks(edge, z, t)
    assert np.array_equal(index, [p["id"] for p in t["patches"]])
    assert not core.any()
    # at the core edge (0.6 of the half-size) still full depth
    assert np.allclose(true_deterioration(th + 0.6 * half / radius * (1 - 1e-9), z, t), signed)
    # far from every patch: the bands at z = 0.5, 5 and 9.5 m, and theta = 0
    far_t, far_z = np.meshgrid(np.linspace(0, 2 * np.pi, 97), [0.5, 5.0, 9.5])
    assert np.all(true_deterioration(far_t, far_z, t) == 0)
    assert np.all(true_deterioration(np.zeros(50), np.linspace(0, 10, 50), t) == 0)
    assert np.all(patch_masks(far_t, far_z, t)[0] == -1)


def test_patch_area_and_volume_match_the_profile():
    t = simulate("paper-none").truth
    for p in t["patches"]:
        wh = p["width_m"] * p["height_m"]
        assert p["area_m2"] == pytest.approx(AREA_FRACTION * wh, rel=2e-3)
        assert p["volume_m3"] == pytest.approx(VOLUME_FRACTION * wh * p["depth_m"], rel=2e-3)
    # an independent Monte Carlo estimate of one footprint's area from the depth function
    p = t["patches"][4]
    radius = t["segments"][0]["radius"]
    rng = np.random.default_rng(0)
    half = 0.5 * p["width_m"]
    s = rng.uniform(-half, half, 400_000)
    z = p["z_m"] + rng.uniform(-half, half, 400_000)
    d = true_deterioration(p["theta_rad"] + s / radius, z, t)
    box = (2 * half) ** 2
    assert np.mean(d != 0) * box == pytest.approx(p["area_m2"], rel=0.01)
    assert np.mean(np.abs(d)) * box == pytest.approx(p["volume_m3"], rel=0.01)
    # a cone stretches the surface by f = sqrt(1 + R'^2); a radial depth D is D / f thick
    # along the normal, so the volume (the shell between R and R + D) is not stretched
    segs = segments_from_dicts([{"type": "cone", "z_min": 0.0, "z_max": 2.0,
                                 "radius_bottom": 5.0, "radius_top": 6.0}])
    area, volume = patch_area_volume(Patch(0, 1, 1.0, 1.0, 0.8, 0.6, 0.05), segs)
    stretch = np.sqrt(1 + 0.5**2)
    assert area == pytest.approx(AREA_FRACTION * 0.48 * stretch, rel=2e-3)
    assert volume == pytest.approx(VOLUME_FRACTION * 0.48 * 0.05, rel=2e-3)
    # past a depth along the normal: the cone's patch reads 0.05 / f = 0.0447 m deep
    assert patch_area_volume(Patch(0, 1, 1.0, 1.0, 0.8, 0.6, 0.05), segs, 0.045) == (0.0, 0.0)
    assert patch_area_volume(Patch(0, 1, 1.0, 1.0, 0.8, 0.6, 0.05), segs, 0.044)[0] > 0.0


def test_patch_area_volume_past_the_repair_depth():
    """The part of a patch at least ``min_depth`` deep, against Monte Carlo on the numpy
    deterioration of a lone patch, and the truth.json fields at the repair depth."""
    segs = segments_from_dicts([{"type": "cylinder", "z_min": 0.0, "z_max": 4.0, "radius": 5.0}])
    patch = Patch(0, -1, 1.0, 2.0, 0.9, 0.7, 0.08)
    model = WallModel(tuple(segs), Distortion(), (patch,))
    rng = np.random.default_rng(5)
    s = rng.uniform(-0.45, 0.45, 600_000)
    z = 2.0 + rng.uniform(-0.35, 0.35, 600_000)
    d = np.abs(true_deterioration(1.0 + s / 5.0, z, model))
    box = 0.9 * 0.7
    for t in (0.0, 0.03, 0.05, 0.079):
        area, volume = patch_area_volume(patch, segs, t)
        past = d > 0 if t == 0.0 else d >= t
        assert area == pytest.approx(np.mean(past) * box, rel=0.01)
        assert volume == pytest.approx(np.mean(d * past) * box, rel=0.01)
    # past depths shrink the area towards the core, and nothing is past the full depth
    a0, _ = patch_area_volume(patch, segs, 0.0)
    a5, _ = patch_area_volume(patch, segs, 0.05)
    assert 0.36 * box < a5 < a0
    assert patch_area_volume(patch, segs, 0.081) == (0.0, 0.0)
    rec = patch.to_dict(segs)
    assert rec["area_past_repair_m2"] == pytest.approx(a5)
    assert rec["volume_past_repair_m3"] == pytest.approx(patch_area_volume(patch, segs, 0.05)[1])
    with pytest.raises(ValueError, match="min_depth_m"):
        patch_area_volume(patch, segs, -0.01)
    # on a distorted wall: area on W = R + distortion, depth along its normal (Monte Carlo with
    # the surface element and normal factor from finite differences of the numpy wall)
    dist = Distortion((DistortionTerm(0.3, 3, 0.4, 2.0, 0.2),))
    bent = WallModel(tuple(segs), dist, ())
    th = 1.0 + s / 5.0

    def w_of(t, h):
        return wall_radius(t, h, bent)

    wv = w_of(th, z)
    w_t = (w_of(th + 1e-5, z) - w_of(th - 1e-5, z)) / 2e-5
    w_z = (w_of(th, z + 1e-4) - w_of(th, z - 1e-4)) / 2e-4
    f = np.sqrt(1 + w_z**2 + (w_t / wv) ** 2)
    element = wv / 5.0 * f
    dn = d / f
    area, volume = patch_area_volume(patch, segs, 0.05, dist)
    assert area == pytest.approx(np.mean((dn >= 0.05) * element) * box, rel=0.01)
    assert volume == pytest.approx(np.mean(dn * (dn >= 0.05) * element) * box, rel=0.01)


def test_distorted_walls_equal_the_numpy_wall_on_the_whole_grid():
    """The integration's walls (sines of z once a column) against R(z) + distortion_radius on
    the broadcast grids, bit for bit, on a profile of three segments and three terms."""
    segs = segments_from_dicts([
        {"type": "cylinder", "z_min": 0.0, "z_max": 1.0, "radius": 5.0},
        {"type": "cone", "z_min": 1.0, "z_max": 2.0, "radius_bottom": 5.0, "radius_top": 6.0},
        {"type": "cylinder", "z_min": 2.0, "z_max": 3.0, "radius": 6.0}])
    dist = Distortion((DistortionTerm(0.3, 3, 0.4, 2.0, 0.2), DistortionTerm(0.05, 7, 1.1, 0.7, 2.0),
                       DistortionTerm(-0.02, 0, 0.0, 5.0, 0.3)), z_origin_m=0.4)
    z = np.linspace(0.5, 2.5, 37)
    theta = 1.0 + np.linspace(-0.3, 0.3, 23)[:, None] / profile_radius(segs, z)[0][None, :]
    ht, hz = 1e-5, 1e-4
    walls = _distorted_walls(segs, dist, theta, z, ht, hz)
    zz = np.broadcast_to(z[None, :], theta.shape)
    for got, (t, h) in zip(walls, ((theta, zz), (theta + ht, zz), (theta - ht, zz), (theta, zz + hz),
                                   (theta, zz - hz)), strict=True):
        want = profile_radius(segs, h.ravel())[0].reshape(h.shape) + distortion_radius(t, h, dist)
        assert np.array_equal(got, want)


def test_paper_determinism_and_seed():
    a = next(simulate("paper-large", seed=3, points=10_000).scans())
    b = next(simulate("paper-large", seed=3, points=10_000).scans())
    c = next(simulate("paper-large", seed=4, points=10_000).scans())
    assert a.xyz.shape == (100, 100, 3)
    assert np.array_equal(a.xyz, b.xyz)
    assert np.array_equal(a.intensity, b.intensity)
    assert not np.array_equal(a.xyz, c.xyz)


def test_invalid_arguments():
    with pytest.raises(ValueError, match="unknown preset 'nope'"):
        simulate("nope")
    with pytest.raises(ValueError, match="seed"):
        simulate("furnace", seed=-1)
    with pytest.raises(ValueError, match="scale must be 1"):
        simulate("paper-small", scale=2.0)
    with pytest.raises(ValueError, match="scale 0.01"):
        simulate("furnace", scale=0.01)
    with pytest.raises(ValueError, match="points"):
        simulate("furnace", points=10)
    assert PRESETS == ("paper-none", "paper-small", "paper-large", "furnace")


# ---------------------------------------------------------------------------------------------
# the wall model: numpy reference against the numba version


def test_numba_wall_matches_numpy_and_its_derivatives(furnace):
    sim, _ = furnace
    t = sim.truth
    z0, z1 = t["wall_z_range_m"]
    rng = np.random.default_rng(1)
    theta = rng.uniform(0, 2 * np.pi, 20_000)
    z = rng.uniform(z0, z1, 20_000)
    # plus every patch's centre and points on its taper
    pt = np.array([p["theta_rad"] for p in t["patches"]])
    pz = np.array([p["z_m"] for p in t["patches"]])
    theta = np.concatenate([theta, pt, pt + 0.01, pt - 0.02])
    z = np.concatenate([z, pz, pz + 0.37 * np.array([p["height_m"] for p in t["patches"]]), pz])
    r, r_th, r_z, det = wall_radius_jit(theta, z, t)
    assert np.abs(r - wall_radius(theta, z, t)).max() < 1e-8
    assert np.abs(det - true_deterioration(theta, z, t)).max() < 1e-12
    # derivatives against central differences, away from the profile's kinks
    h = 1e-6
    kinks = np.array([s["z_min"] for s in t["segments"]][1:])
    ok = np.min(np.abs(z[:, None] - kinks[None, :]), axis=1) > 1e-4
    d_th = (wall_radius(theta + h, z, t) - wall_radius(theta - h, z, t)) / (2 * h)
    d_z = (wall_radius(theta, z + h, t) - wall_radius(theta, z - h, t)) / (2 * h)
    assert np.abs(r_th - d_th)[ok].max() < 1e-5
    assert np.abs(r_z - d_z)[ok].max() < 1e-5


# ---------------------------------------------------------------------------------------------
# the furnace preset


def test_furnace_truth(furnace):
    sim, scans = furnace
    t = sim.truth
    assert json.loads(json.dumps(t)) == t
    assert t["preset"] == "furnace"
    assert t["seed"] == 7
    assert t["scale"] == 1.0
    d = np.array(t["axis"]["direction"])
    assert np.linalg.norm(d) == pytest.approx(1.0)
    assert d[2] > 0
    assert 0.2 <= np.degrees(np.arccos(d[2])) <= 0.5
    assert t["axis"]["point"][0] == pytest.approx(500012, abs=2)
    assert [s["type"] for s in t["segments"]] == ["cylinder", "cone", "cylinder", "torus"]
    heights = [s["z_max"] - s["z_min"] for s in t["segments"]]
    assert np.allclose(heights, [7.20, 1.10, 13.75, 0.85])
    z0, z1 = t["wall_z_range_m"]
    assert z0 == pytest.approx(100, abs=1)
    assert z1 - z0 == pytest.approx(22.9)
    segs = segments_from_dicts(t["segments"])
    zz = np.linspace(z0, z1 - 1e-9, 2001)
    radius, slope = profile_radius(segs, zz)
    assert radius.max() == pytest.approx(6.4)
    assert radius[0] == pytest.approx(5.8)
    for lower, upper in zip(segs[:-1], segs[1:], strict=True):         # continuous
        zb = np.array([upper.z_min])
        assert lower.radius(zb)[0][0] == pytest.approx(upper.radius(zb)[0][0], abs=1e-9)
    torus = t["segments"][3]
    assert torus["tube_radius"] >= 0.85
    assert torus["sign"] == 1
    assert segs[3].radius(np.array([torus["z_min"]]))[1][0] == 0.0    # tangent at its bottom
    assert np.all(slope[zz > torus["z_min"] + 0.01] < 0)
    assert radius[-1] < 6.4 - 0.3                                      # curving inwards
    # distortion: a few cm to ~10 cm
    th, zg = np.meshgrid(np.linspace(0, 2 * np.pi, 241), np.linspace(z0, z1, 121))
    dist = distortion_radius(th, zg, WallModel.from_truth(t).distortion)
    assert 0.03 < np.abs(dist).max() <= 0.12
    # patches: both signs, depths 2-15 cm, sizes 0.3-1.5 m, up high too, no overlap
    ps = t["patches"]
    assert 10 <= len(ps) <= 16
    assert {p["kind"] for p in ps} == {"wearing", "scaffolding"}
    assert all(0.02 <= p["depth_m"] <= 0.15 for p in ps)
    assert all(0.3 <= p[k] <= 1.5 for p in ps for k in ("width_m", "height_m"))
    assert max(p["z_m"] for p in ps) > z0 + 15
    assert min(p["z_m"] for p in ps) < z0 + 8
    for i, p in enumerate(ps):
        rp = profile_radius(segs, np.array([p["z_m"]]))[0][0]
        for q in ps[i + 1:]:
            dz = abs(p["z_m"] - q["z_m"]) - 0.5 * (p["height_m"] + q["height_m"])
            ds = abs(np.angle(np.exp(1j * (p["theta_rad"] - q["theta_rad"])))) * (rp - 0.2) \
                - 0.5 * (p["width_m"] + q["width_m"])
            assert dz > 0 or ds > 0, (p["id"], q["id"])
    assert len(t["scanners"]) == sim.n_scans == len(scans) == 12


def test_furnace_wall_hits_lie_on_the_true_wall(furnace):
    sim, scans = furnace
    t = sim.truth
    frame = AxisFrame.from_dict(t["axis"])
    sigma = t["noise_sigma_m"]
    res = []
    for scan in scans:
        th, z, r = frame.to_cylindrical(_world(scan)[scan.hit == WALL])
        res.append(r - wall_radius(th, z, t))
    res = np.concatenate(res)
    assert res.size > 0.5 * FURNACE_POINTS
    assert np.abs(res).max() < 6 * sigma
    assert np.mean(np.abs(res) > 4 * sigma) < 1e-3
    assert 0.5 * sigma < res.std() < sigma                    # range noise seen radially
    assert abs(res.mean()) < 0.05 * sigma


def test_furnace_occluder_and_floor_points(furnace):
    sim, scans = furnace
    t = sim.truth
    frame = AxisFrame.from_dict(t["axis"])
    e1, e2, _ = frame.basis()
    p0 = np.asarray(t["axis"]["point"])
    occ = t["occluders"]
    tol = 6 * t["noise_sigma_m"]
    seen = set()
    for scan in scans:
        w = _world(scan)
        for kind in (FLOOR, PIPE, PLATFORM):
            q = w[scan.hit == kind]
            if not len(q):
                continue
            seen.add(kind)
            _, z, r = frame.to_cylindrical(q)
            if kind == FLOOR:
                assert np.abs(z - occ["floor_z_m"]).max() < tol
                assert r.max() < 5.8 + 0.3
            elif kind == PLATFORM:
                pl = occ["platform"]
                assert np.abs(z - pl["z_m"]).max() < tol
                assert r.min() > pl["inner_radius_m"] - tol
                assert r.max() < pl["outer_radius_m"] + tol
            else:
                x, y = (q - p0) @ e1, (q - p0) @ e2
                dist = np.min([np.abs(np.hypot(x - p["x_m"], y - p["y_m"]) - p["radius_m"])
                               for p in occ["pipes"]], axis=0)
                assert dist.max() < tol
    assert seen == {FLOOR, PIPE, PLATFORM}


def test_registration_matrices_and_scanner_frames(furnace):
    sim, scans = furnace
    t = sim.truth
    yaws = []
    for scan, sc in zip(scans, t["scanners"], strict=True):
        rot = scan.matrix[:3, :3]
        assert np.allclose(rot @ rot.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(rot) == pytest.approx(1.0)
        assert np.array_equal(scan.matrix[:3, 3], np.zeros(3))
        assert scan.matrix[3, 3] == 1.0
        assert np.allclose(scan.matrix[3, :3], scan.scanner_position)
        assert np.allclose(scan.matrix[3, :3], sc["position"])
        assert np.array_equal(rot, scan.scanner_axes)
        assert rot[2, 2] > np.cos(np.radians(0.2))                   # levelled, a tiny tilt
        yaws.append(np.arctan2(rot[0, 1], rot[0, 0]))
        # points lie along their grid directions in the scanner frame, NaN where missing
        valid = scan.hit > 0
        assert np.array_equal(valid, np.isfinite(scan.xyz).all(axis=-1))
        assert np.all(np.isnan(scan.xyz[~valid]))
        assert np.all(scan.intensity[~valid] == 0.5)
        rng = np.linalg.norm(scan.xyz[valid], axis=-1)
        dirs = _directions(t, scan.hit.shape)[valid]
        assert np.abs(scan.xyz[valid] / rng[:, None] - dirs).max() < 1e-12
        assert np.all((scan.intensity >= 0) & (scan.intensity <= 1))
    # the frames are not in world orientation: the yaws spread round the circle
    assert np.ptp(np.unwrap(np.sort(yaws))) > np.pi / 2
    assert np.std(np.cos(yaws)) > 0.3


def test_density_falls_with_height_and_missing_returns(furnace):
    sim, scans = furnace
    t = sim.truth
    frame = AxisFrame.from_dict(t["axis"])
    z0, _ = t["wall_z_range_m"]
    zs = np.concatenate([frame.to_cylindrical(_world(s)[s.hit == WALL])[1] for s in scans]) - z0
    low = np.count_nonzero((zs > 2) & (zs < 6)) / 4.0
    high = np.count_nonzero((zs > 16) & (zs < 20)) / 4.0
    assert high > 0
    assert low > 2.5 * high
    hits = np.concatenate([s.hit.ravel() for s in scans])
    missing = np.mean(hits == 0)
    assert 0.02 < missing < 0.2
    # rays looking straight up from the bottom escape through the top opening
    top_rows = np.mean([np.mean(s.hit[:, :3] == 0) for s in scans[:9]])
    assert top_rows > 0.2


def test_rays_against_a_naive_march(furnace):
    """Each sampled ray, marched in 2 mm steps through the numpy truth: the scan's hit kind
    and range must match the first crossing (within the range noise)."""
    sim, scans = furnace
    t = sim.truth
    frame = AxisFrame.from_dict(t["axis"])
    e1, e2, _ = frame.basis()
    p0 = np.asarray(t["axis"]["point"])
    occ = t["occluders"]
    z0, z1 = t["wall_z_range_m"]
    sigma = t["noise_sigma_m"]
    rng = np.random.default_rng(5)
    checked = {k: 0 for k in range(5)}
    for si in (0, 4, 10):
        scan = scans[si]
        dirs = _directions(t, scan.hit.shape)
        flat = rng.choice(scan.hit.size, 60, replace=False)
        for j, i in zip(*np.unravel_index(flat, scan.hit.shape), strict=True):
            o = scan.matrix[3, :3]
            d = dirs[j, i] @ scan.matrix[:3, :3]
            _, oz, _ = frame.to_cylindrical(o)
            dz = d @ np.asarray(t["axis"]["direction"])
            # occluders, analytically, in the axis frame
            ox, oy, dx, dy = (o - p0) @ e1, (o - p0) @ e2, d @ e1, d @ e2
            cand = {}
            if dz < 0:
                cand[FLOOR] = (occ["floor_z_m"] - oz) / dz
            pl = occ["platform"]
            if dz != 0:
                tp = (pl["z_m"] - oz) / dz
                rp = np.hypot(ox + tp * dx, oy + tp * dy)
                if tp > 0 and pl["inner_radius_m"] <= rp <= pl["outer_radius_m"]:
                    cand[PLATFORM] = tp
            for p in occ["pipes"]:
                a, b = ox - p["x_m"], oy - p["y_m"]
                qa, qb, qc = dx * dx + dy * dy, a * dx + b * dy, a * a + b * b - p["radius_m"] ** 2
                disc = qb * qb - qa * qc
                if disc > 0 and qb < 0:
                    tt = (-qb - np.sqrt(disc)) / qa
                    if occ["floor_z_m"] <= oz + tt * dz <= p["z_top_m"]:
                        cand[PIPE] = min(cand.get(PIPE, np.inf), tt)
            t_occ = min(cand.values(), default=np.inf)
            t_end = min(t_occ, 60.0, (z1 - oz) / dz if dz > 0 else np.inf)
            ts = np.arange(0.0, min(t_end, 60.0) + 0.002, 0.002)
            th, zz, r = frame.to_cylindrical(o + ts[:, None] * d)
            f = r - wall_radius(th, zz, t)
            cross = np.flatnonzero((f[1:] >= 0) & (ts[1:] <= t_end))
            kind, t_true = MISS_KIND, np.inf
            if cross.size:
                lo, hi = ts[cross[0]], ts[cross[0] + 1]
                for _ in range(30):
                    mid = 0.5 * (lo + hi)
                    th, zz, r = frame.to_cylindrical(o + mid * d)
                    lo, hi = (mid, hi) if r < wall_radius(th, zz, t) else (lo, mid)
                kind, t_true = WALL, 0.5 * (lo + hi)
            elif t_occ < 60.0:
                kind = min(cand, key=cand.get)
                t_true = cand[kind]
            got = scan.hit[j, i]
            if got == 0:
                # missing: escaped, out of range, or a dropped return
                checked[0] += 1
                continue
            assert got == kind, (si, j, i, got, kind)
            assert abs(np.linalg.norm(scan.xyz[j, i]) - t_true) < 6 * sigma
            checked[int(got)] += 1
    assert checked[WALL] > 60
    assert checked[FLOOR] > 10



@pytest.mark.slow  # three whole furnace simulations
def test_furnace_determinism_threads_and_seed():
    a = simulate("furnace", seed=11, points=24_000)
    b = simulate("furnace", seed=11, points=24_000)
    c = simulate("furnace", seed=12, points=24_000)
    assert a.truth == b.truth
    assert a.truth != c.truth
    s_a, s_b, s_c = a.scan(5), b.scan(5), c.scan(5)
    for name in ("xyz", "intensity", "hit", "matrix"):
        assert np.array_equal(getattr(s_a, name), getattr(s_b, name), equal_nan=True)
    assert not np.array_equal(s_a.xyz, s_c.xyz, equal_nan=True)
    # one scan does not depend on the others having been generated
    assert np.array_equal(list(a.scans())[5].xyz, s_a.xyz, equal_nan=True)
    # the number of threads does not change a bit
    if numba.config.NUMBA_NUM_THREADS >= 2:
        before = numba.get_num_threads()
        try:
            numba.set_num_threads(1)
            one = a.scan(2)
            numba.set_num_threads(2)
            two = a.scan(2)
        finally:
            numba.set_num_threads(before)
        assert np.array_equal(one.xyz, two.xyz, equal_nan=True)
        assert np.array_equal(one.intensity, two.intensity)
    # points changes the grids, not the truth
    d = simulate("furnace", seed=11, points=48_000)
    assert {k: v for k, v in d.truth.items() if k not in ("grid", "points")} == \
        {k: v for k, v in a.truth.items() if k not in ("grid", "points")}
    assert d.truth["points"] > a.truth["points"]


def test_furnace_scale_and_points():
    sim = simulate("furnace", seed=2, scale=0.5, points=36_000)
    t = sim.truth
    heights = [s["z_max"] - s["z_min"] for s in t["segments"]]
    assert np.allclose(heights, 0.5 * np.array([7.20, 1.10, 13.75, 0.85]))
    assert t["segments"][0]["radius"] == pytest.approx(2.9)
    assert all(p["depth_m"] <= 0.075 + 1e-12 for p in t["patches"])
    assert t["points"] == pytest.approx(36_000, rel=0.05)
    g = t["grid"]
    assert 2.2 < g["columns"] / g["rows"] < 3.0                 # equal angular steps
    assert g["azimuth_step_rad"] == pytest.approx(g["zenith_step_rad"], rel=0.02)
    scan = sim.scan(9)                                           # a platform scanner
    frame = AxisFrame.from_dict(t["axis"])
    th, z, r = frame.to_cylindrical(_world(scan)[scan.hit == WALL])
    assert np.abs(r - wall_radius(th, z, t)).max() < 6 * t["noise_sigma_m"]
    assert t["scanners"][9]["position"][2] > t["scanners"][0]["position"][2] + 4


def test_true_deterioration_on_the_furnace(furnace):
    sim, _ = furnace
    t = sim.truth
    th = np.array([p["theta_rad"] for p in t["patches"]])
    z = np.array([p["z_m"] for p in t["patches"]])
    signed = np.array([p["sign"] * p["depth_m"] for p in t["patches"]])
    assert np.array_equal(true_deterioration(th, z, t), signed)
    index, core = patch_masks(th, z, t)
    assert np.array_equal(index, np.arange(len(th)))
    assert core.all()
    # the footprint and core extents along z
    hh = np.array([p["height_m"] for p in t["patches"]]) / 2
    index, core = patch_masks(th, z + (CORE_FRACTION + 0.2) * hh, t)
    assert np.array_equal(index, np.arange(len(th)))
    assert not core.any()
    assert np.all(patch_masks(th, z + 1.001 * hh, t)[0] == -1)
    assert np.all(true_deterioration(th, z + 1.001 * hh, t) == 0)
    # from a JSON round trip too
    again = json.loads(json.dumps(t))
    assert np.array_equal(true_deterioration(th, z, again), signed)
