"""Tests of the deterioration-region kernels: geometry against known truth, a naive whole-map
reference, and band-split merges against labelling the whole map at once."""

from __future__ import annotations

import dataclasses
import math
from collections import deque

import numpy as np
import pytest
from scipy import ndimage

from furnace_wall.tasks.regions import (
    KINDS,
    RegionGrid,
    RegionRule,
    active_row_runs,
    band_layout,
    band_partials,
    chessboard_distance,
    gap_pixels,
    halo_columns,
    label_band,
    merge_partials,
    pixel_area_m2,
    regions_of_map,
    square_filter,
)

TWO_PI = 2.0 * math.pi
R_M = 3.0


def cylinder(radius_m: float = R_M):
    """evaluate() of a cylinder about the map axis (R constant)."""

    def evaluate(theta, z):
        theta = np.asarray(theta, dtype=np.float64)
        return np.full_like(theta, radius_m), np.zeros_like(theta), np.zeros_like(theta)

    return evaluate


def cone(r0_m: float, slope: float, z0_m: float):
    """evaluate() of a cone R = r0 + slope (z - z0)."""

    def evaluate(theta, z):
        z = np.asarray(z, dtype=np.float64)
        return r0_m + slope * (z - z0_m), np.zeros_like(z), np.full_like(z, slope)

    return evaluate


def wavy(theta, z):
    """A surface with theta and z slopes (R = 3 + 0.2 cos 2 theta + 0.1 z)."""
    theta = np.asarray(theta, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    return 3.0 + 0.2 * np.cos(2 * theta) + 0.1 * z, -0.4 * np.sin(2 * theta), np.full_like(z, 0.1)


def make_grid(n_z: int, n_theta: int, pixel_z_m: float = 0.01, z_min_m: float = 1.0):
    return RegionGrid(n_z, n_theta, z_min_m, pixel_z_m, TWO_PI / n_theta)


def healthy_map(n_z: int, n_theta: int, seed: int = 0, noise_m: float = 0.003) -> np.ndarray:
    return np.random.default_rng(seed).normal(0.0, noise_m, (n_z, n_theta)).astype(np.float32)


def by_kind(regions, kind):
    return [r for r in regions if r["kind"] == kind]


# ----------------------------------------------------------------------------- naive reference
def naive_regions(d, grid: RegionGrid, rule: RegionRule, evaluate, kind: str) -> list[dict]:
    """The module docstring's rules read literally, on the whole periodic map, with float sums
    (``math.fsum``) and breadth-first searches that track unrolled columns."""
    nz, nt = d.shape
    g = rule.gap_px
    sign = KINDS[kind]
    finite = np.isfinite(d)
    mask = np.zeros(d.shape, bool)
    mask[finite] = sign * d[finite] >= rule.min_depth_m
    nan = ~finite
    healthy = finite & ~mask

    def window(r, c):
        for rr in range(max(0, r - g), min(nz - 1, r + g) + 1):
            for dc in range(-g, g + 1):
                yield rr, (c + dc) % nt

    dil = np.array([[any(mask[p] for p in window(r, c)) for c in range(nt)] for r in range(nz)])
    clo = np.array([[all(dil[p] for p in window(r, c)) for c in range(nt)] for r in range(nz)])

    def chessboard(src, r, c):
        """Chessboard distance to the nearest src pixel (columns periodic), or infinity."""
        best = math.inf
        for r2, c2 in zip(*np.nonzero(src), strict=True):
            dc = abs(c2 - c)
            best = min(best, max(abs(r2 - r), min(dc, nt - dc)))
        return best

    nearer = np.zeros(d.shape, bool)
    if g > 0:
        for r, c in zip(*np.nonzero(nan), strict=True):
            dm, dh = chessboard(mask, r, c), chessboard(healthy, r, c)
            nearer[r, c] = dm <= g and dm < dh <= 2 * g
    filled = nan & (clo | nearer)
    bridged = mask | (nan & dil)
    foot = mask | filled

    def search(inside, steps):
        comp = -np.ones(d.shape, int)
        ucol = np.zeros(d.shape, int)
        rings = []
        for r0 in range(nz):
            for c0 in range(nt):
                if not inside[r0, c0] or comp[r0, c0] >= 0:
                    continue
                k = len(rings)
                rings.append(False)
                comp[r0, c0], ucol[r0, c0] = k, c0
                queue = deque([(r0, c0)])
                while queue:
                    r, c = queue.popleft()
                    for dr, dc in steps:
                        r2 = r + dr
                        if not 0 <= r2 < nz:
                            continue
                        c2 = (c + dc) % nt
                        if not inside[r2, c2]:
                            continue
                        u2 = ucol[r, c] + dc
                        if comp[r2, c2] < 0:
                            comp[r2, c2], ucol[r2, c2] = k, u2
                            queue.append((r2, c2))
                        elif ucol[r2, c2] != u2:
                            rings[k] = True
        return comp, ucol, rings

    eight = [(a, b) for a in (-1, 0, 1) for b in (-1, 0, 1) if (a, b) != (0, 0)]
    four = [(-1, 0), (1, 0), (0, -1), (0, 1)]
    comp, ucol, rings = search(bridged, eight)
    hcomp, hcol, _ = search(nan & ~filled, four)
    members: dict[int, list[tuple[int, int, int]]] = {k: [] for k in range(len(rings))}
    for r in range(nz):
        for c in range(nt):
            if foot[r, c]:
                members[comp[r, c]].append((r, c, ucol[r, c]))
    # holes
    for h in range(hcomp.max() + 1):
        pix = list(zip(*np.nonzero(hcomp == h), strict=True))
        bad, owners, shift = False, set(), None
        for r, c in pix:
            if r == 0 or r == nz - 1:
                bad = True
            for dr, dc in four:
                r2, c2 = r + dr, (c + dc) % nt
                if not 0 <= r2 < nz or hcomp[r2, c2] == h:
                    continue
                if healthy[r2, c2]:
                    bad = True
                elif foot[r2, c2]:
                    owners.add(comp[r2, c2])
                    if shift is None:
                        shift = ucol[r2, c2] - (hcol[r, c] + dc)
        if not bad and len(owners) == 1:
            (k,) = owners
            members[k] += [(r, c, hcol[r, c] + shift) for r, c in pix]
    out = []
    for k, pix in members.items():
        obs = [(r, c, u) for r, c, u in pix if mask[r, c]]
        if not obs:
            continue
        rows = np.array([p[0] for p in pix])
        cols = np.array([p[1] for p in pix])
        us = np.array([p[2] for p in pix])
        theta = (cols + 0.5) * grid.pixel_theta_rad
        z = grid.z_min_m + (rows + 0.5) * grid.pixel_z_m
        area = pixel_area_m2(*evaluate(theta, z), grid.pixel_theta_rad, grid.pixel_z_m)
        is_obs = mask[rows, cols]
        depth = np.abs(d[rows, cols].astype(np.float64))
        a_all = math.fsum(area)
        a_obs = math.fsum(area[is_obs])
        v_obs = math.fsum(depth[is_obs] * area[is_obs])
        if a_all < rule.min_area_m2:
            continue
        us = us - (us.min() // nt) * nt
        if rings[k] or us.max() - us.min() + 1 >= nt:
            t_lo, t_hi = 0.0, TWO_PI
            if rings[k]:
                ct = math.atan2(math.fsum(area * np.sin(theta)),
                                math.fsum(area * np.cos(theta))) % TWO_PI
            else:
                ct = (math.fsum(area * (us + 0.5)) / a_all * grid.pixel_theta_rad) % TWO_PI
        else:
            t_lo = us.min() * grid.pixel_theta_rad
            t_hi = ((us.max() + 1) % nt if us.max() + 1 > nt else us.max() + 1) * \
                grid.pixel_theta_rad
            ct = (math.fsum(area * (us + 0.5)) / a_all * grid.pixel_theta_rad) % TWO_PI
        out.append({
            "kind": kind, "area_m2": a_all, "mean_depth_m": v_obs / a_obs,
            "max_depth_m": float(depth[is_obs].max()), "volume_m3": v_obs / a_obs * a_all,
            "centroid_theta_rad": ct,
            "centroid_z_m": math.fsum(area * z) / a_all,
            "bbox": [t_lo, grid.z_min_m + rows.min() * grid.pixel_z_m, t_hi,
                     grid.z_min_m + (rows.max() + 1) * grid.pixel_z_m],
            "n_pixels": int(is_obs.sum()), "n_filled": int((~is_obs).sum()),
        })
    return out


def _key(r):
    return (r["kind"], r["n_pixels"], r["n_filled"], round(r["centroid_z_m"], 6),
            round(r["centroid_theta_rad"], 6))


def assert_same_regions(got, want, rtol=1e-9):
    got = sorted(got, key=_key)
    want = sorted(want, key=_key)
    assert len(got) == len(want)
    for a, b in zip(got, want, strict=True):
        for k in ("kind", "n_pixels", "n_filled"):
            assert a[k] == b[k]
        for k in ("area_m2", "mean_depth_m", "max_depth_m", "volume_m3", "centroid_z_m"):
            assert a[k] == pytest.approx(b[k], rel=rtol, abs=1e-12), k
        dt = (a["centroid_theta_rad"] - b["centroid_theta_rad"] + math.pi) % TWO_PI - math.pi
        assert abs(dt) < 1e-9
        assert a["bbox"] == pytest.approx(b["bbox"], rel=1e-12, abs=1e-12)


def random_map(seed: int, n_z: int, n_theta: int) -> np.ndarray:
    """Blobs of +-depth (some across theta = 0), random and blocky NaN, noise."""
    rng = np.random.default_rng(seed)
    d = rng.normal(0.0, 0.01, (n_z, n_theta))
    rr, cc = np.mgrid[0:n_z, 0:n_theta]
    for _ in range(rng.integers(2, 7)):
        r0, c0 = rng.uniform(0, n_z), rng.uniform(0, n_theta)
        h, w = rng.uniform(1, n_z / 2), rng.uniform(1, n_theta / 2)
        dc = (cc - c0 + n_theta / 2) % n_theta - n_theta / 2
        inside = ((rr - r0) / h) ** 2 + (dc / w) ** 2 < 1
        d[inside] += rng.choice([-1, 1]) * rng.uniform(0.06, 0.12)
    d[rng.random(d.shape) < rng.uniform(0.0, 0.5)] = np.nan
    for _ in range(rng.integers(0, 4)):
        r0, c0 = rng.integers(0, n_z), rng.integers(0, n_theta)
        d[r0:r0 + rng.integers(1, 8), c0:c0 + rng.integers(1, 8)] = np.nan
    return d.astype(np.float32)


# ----------------------------------------------------------------------------- small helpers
def test_square_filter_matches_scipy():
    rng = np.random.default_rng(3)
    for shape, g in [((37, 53), 3), ((5, 9), 4), ((100, 7), 2), ((3, 3), 5), ((1, 40), 1)]:
        m = rng.random(shape) < 0.15
        dil = square_filter(m, g, erode=False)
        ero = square_filter(dil, g, erode=True)
        size = 2 * g + 1
        ref_dil = ndimage.maximum_filter(m.view(np.uint8), size=size, mode="constant", cval=0)
        ref_ero = ndimage.minimum_filter(ref_dil, size=size, mode="nearest")
        np.testing.assert_array_equal(dil, ref_dil.view(bool))
        np.testing.assert_array_equal(ero, ref_ero.view(bool))


def test_layout_halo_and_gap():
    assert band_layout(10, 4) == [(0, 4), (4, 8), (8, 10)]
    np.testing.assert_array_equal(halo_columns(0, 3, 2, 10), [8, 9, 0, 1, 2, 3, 4])
    np.testing.assert_array_equal(halo_columns(8, 10, 2, 10), [6, 7, 8, 9, 0, 1])
    np.testing.assert_array_equal(halo_columns(0, 2, 3, 2), [1, 0, 1, 0, 1, 0, 1, 0])
    assert gap_pixels(0.025, 0.01) == 3
    assert gap_pixels(0.025, 0.0015) == 17
    assert gap_pixels(0.02, 0.01) == 2
    assert gap_pixels(0.0, 0.01) == 0
    assert gap_pixels(0.001, 0.01) == 1
    assert RegionRule(gap_px=0).halo == 1
    assert RegionRule(gap_px=4).halo == 8


@pytest.mark.parametrize("bad", [{"min_depth_m": 0.0}, {"gap_px": -1}, {"gap_px": 1.5},
                                 {"min_area_m2": -1.0}])
def test_rule_rejects_bad_values(bad):
    with pytest.raises(ValueError, match="must be"):
        RegionRule(**bad)


def test_pixel_area_formula():
    a = pixel_area_m2(np.array([2.0]), np.array([1.0]), np.array([0.5]), 0.01, 0.02)
    assert a[0] == pytest.approx(2.0 * 0.01 * 0.02 * math.sqrt(1 + 0.25 + 0.25))


# ----------------------------------------------------------------------------- geometry truth
def test_rectangle_area_volume_depth_and_bbox():
    grid = make_grid(200, 1200)
    d = healthy_map(200, 1200)
    d[40:90, 300:420] = 0.08      # wearing, 50 x 120 px
    d[120:150, 700:760] = -0.065  # scaffolding
    regs = regions_of_map(d, grid, RegionRule(0.05, 3, 0.01), cylinder())
    assert [r["id"] for r in regs] == [1, 2]
    w, s = regs
    assert (w["kind"], s["kind"]) == ("wearing", "scaffolding")
    dth = grid.pixel_theta_rad
    area = R_M * 120 * dth * 50 * 0.01
    assert w["area_m2"] == pytest.approx(area, rel=1e-9)
    assert w["volume_m3"] == pytest.approx(0.08 * area, rel=1e-6)
    assert w["mean_depth_m"] == pytest.approx(0.08, rel=1e-6)
    assert w["max_depth_m"] == pytest.approx(0.08, rel=1e-6)
    assert w["n_pixels"] == 6000
    assert w["n_filled"] == 0
    assert w["bbox"] == pytest.approx([300 * dth, 1.4, 420 * dth, 1.9])
    assert w["centroid_theta_rad"] == pytest.approx(360 * dth)
    assert w["centroid_z_m"] == pytest.approx(1.65)
    assert s["area_m2"] == pytest.approx(R_M * 60 * dth * 0.3, rel=1e-9)
    assert s["mean_depth_m"] == pytest.approx(0.065, rel=1e-6)  # a positive depth
    assert s["volume_m3"] == pytest.approx(0.065 * s["area_m2"], rel=1e-6)


def test_disc_area_and_volume_within_one_percent():
    # pixels of 1 cm on the unrolled wall: theta pixel = 0.01 / R
    n_theta = round(TWO_PI * R_M / 0.01)
    grid = make_grid(120, n_theta)
    d = healthy_map(120, n_theta, seed=1)
    s = (np.arange(n_theta) + 0.5) * grid.pixel_theta_rad * R_M
    z = grid.z_min_m + (np.arange(120) + 0.5) * 0.01
    rad = 0.4
    inside = (s[None, :] - 5.0) ** 2 + (z[:, None] - 1.6) ** 2 < rad**2
    d[inside] = -0.07
    (reg,) = regions_of_map(d, grid, RegionRule(0.05, 2, 0.01), cylinder())
    true_area = math.pi * rad**2
    assert reg["kind"] == "scaffolding"
    assert reg["area_m2"] == pytest.approx(true_area, rel=0.01)
    assert reg["volume_m3"] == pytest.approx(0.07 * true_area, rel=0.01)
    assert reg["centroid_theta_rad"] * R_M == pytest.approx(5.0, abs=0.005)
    assert reg["centroid_z_m"] == pytest.approx(1.6, abs=0.005)


def test_cone_area_uses_the_slant_height():
    slope = 0.75                     # dR/dz: surface element x sqrt(1 + 0.5625) = 1.25
    grid = make_grid(100, 900)
    ev = cone(4.0, slope, 1.0)
    d = healthy_map(100, 900, seed=2)
    d[20:80, 100:250] = 0.1
    (reg,) = regions_of_map(d, grid, RegionRule(0.05, 1, 0.0), ev)
    z0, z1 = 1.0 + 0.2, 1.0 + 0.8
    theta_w = 150 * grid.pixel_theta_rad
    true = theta_w * 1.25 * ((4.0 * (z1 - z0)) + slope * ((z1 - 1.0) ** 2 - (z0 - 1.0) ** 2) / 2)
    assert reg["area_m2"] == pytest.approx(true, rel=1e-6)


def test_nan_holes_inside_a_region_are_filled_and_do_not_split_it():
    grid = make_grid(150, 1000)
    d = healthy_map(150, 1000, seed=4)
    rng = np.random.default_rng(5)
    d[30:110, 200:400] = 0.09
    d[60:80, 250:290] = np.nan                            # a big hole (occlusion)
    d[95:105, 210:395] = np.nan                           # a 10-row NaN strip nearly across it
    sub = d[31:109, 201:399]                              # (the region's rim stays observed)
    sub[rng.random(sub.shape) < 0.3] = np.nan             # missing returns
    rule = RegionRule(0.05, 2, 0.01)
    regs = regions_of_map(d, grid, rule, cylinder())
    assert len(regs) == 1
    (reg,) = regs
    full = R_M * 200 * grid.pixel_theta_rad * 80 * 0.01
    assert reg["area_m2"] == pytest.approx(full, rel=1e-9)
    assert reg["n_pixels"] + reg["n_filled"] == 80 * 200
    assert reg["n_filled"] == int(np.isnan(d[30:110, 200:400]).sum())
    assert reg["volume_m3"] == pytest.approx(0.09 * full, rel=1e-6)


def test_hole_open_to_healthy_wall_is_not_filled():
    grid = make_grid(100, 600)
    d = healthy_map(100, 600, seed=6)
    d[20:80, 100:200] = 0.08
    d[40:60, 150:230] = np.nan       # a NaN notch from inside the region out to healthy wall
    rule = RegionRule(0.05, 2, 0.0)
    (reg,) = regions_of_map(d, grid, rule, cylinder())
    px = R_M * grid.pixel_theta_rad * 0.01
    assert reg["n_pixels"] == 60 * 100 - 20 * 50
    # not enclosed and wider than the closing reaches: only the notch pixels by its mouth that
    # are nearer the region than the healthy wall past it are filled (5 at each corner)
    assert reg["n_filled"] == 10
    assert reg["area_m2"] == pytest.approx((reg["n_pixels"] + 10) * px, rel=1e-9)
    d[40:60, 190:200] = 0.08         # close the notch (and observe the wall past it): a hole
    d[40:60, 200:230] = 0.0
    (reg,) = regions_of_map(d, grid, rule, cylinder())
    assert reg["n_filled"] == 20 * 40
    assert reg["area_m2"] == pytest.approx(6000 * px, rel=1e-9)


def test_sparse_points_make_one_region_reaching_half_way_to_healthy_points():
    grid = make_grid(200, 1500)
    d = np.full((200, 1500), np.nan, dtype=np.float32)
    obs = np.zeros(d.shape, bool)
    obs[::4, ::4] = True                    # the sparse top: one point every 4 pixels
    d[obs] = np.random.default_rng(7).normal(0, 0.003, obs.sum())
    patch = np.zeros(d.shape, bool)
    patch[40:121, 400:601] = True           # observed points at rows 40..120, cols 400..600
    d[patch & obs] = 0.07
    regs = regions_of_map(d, grid, RegionRule(0.05, 2, 0.01), cylinder())
    assert len(regs) == 1
    (reg,) = regs
    # the closing fills the points' hull, rows 40..120 x cols 400..600; the pixels nearer a
    # patch point than a healthy one (4 pixels further out) add one more row / column a side
    footprint = R_M * 203 * grid.pixel_theta_rad * 83 * 0.01
    assert reg["n_pixels"] == int((patch & obs).sum())
    assert reg["n_pixels"] + reg["n_filled"] == 203 * 83
    assert reg["area_m2"] == pytest.approx(footprint, rel=1e-9)
    assert reg["volume_m3"] == pytest.approx(0.07 * footprint, rel=1e-6)
    assert reg["bbox"][1:4:2] == pytest.approx([1.39, 2.22])
    # without bridging the points are 1-pixel specks, each far below the minimum area
    assert regions_of_map(d, grid, RegionRule(0.05, 1, 0.01), cylinder()) == []


def test_regions_ten_cm_apart_stay_separate_but_a_bridged_gap_joins():
    grid = make_grid(100, 1200)            # 1 cm pixels along z
    d = healthy_map(100, 1200, seed=8)
    d[20:80, 100:300] = 0.08
    d[20:80, 310:500] = 0.08               # 10 px = 10 cm of unobserved wall between
    d[20:80, 300:310] = np.nan
    rule = RegionRule(0.05, gap_pixels(0.025, 0.01), 0.01)
    assert len(regions_of_map(d, grid, rule, cylinder())) == 2
    d[20:80, 300:306] = 0.08               # now a 4 cm gap of NaN: bridged and filled
    (reg,) = regions_of_map(d, grid, rule, cylinder())
    assert reg["n_filled"] == 60 * 4
    assert reg["area_m2"] == pytest.approx(R_M * 400 * grid.pixel_theta_rad * 0.6, rel=1e-9)


def test_observed_healthy_pixels_never_bridge():
    grid = make_grid(60, 400)
    d = healthy_map(60, 400, seed=9)
    d[10:50, 100:150] = 0.08
    d[10:50, 152:200] = 0.08               # a 2-column healthy observed strip between
    assert len(regions_of_map(d, grid, RegionRule(0.05, 3, 0.0), cylinder())) == 2


def test_wearing_and_scaffolding_are_separate_kinds():
    grid = make_grid(60, 400)
    d = healthy_map(60, 400, seed=10)
    d[10:50, 100:150] = 0.08
    d[10:50, 150:200] = -0.08
    regs = regions_of_map(d, grid, RegionRule(0.05, 3, 0.0), cylinder())
    assert sorted(r["kind"] for r in regs) == ["scaffolding", "wearing"]
    assert all(r["n_pixels"] == 2000 for r in regs)


def test_theta_wrap_region_is_one():
    grid = make_grid(100, 800)
    d = healthy_map(100, 800, seed=11)
    d[30:70, 770:] = 0.06
    d[30:70, :50] = 0.06
    regs = regions_of_map(d, grid, RegionRule(0.05, 2, 0.01), cylinder())
    assert len(regs) == 1
    (reg,) = regs
    dth = grid.pixel_theta_rad
    assert reg["area_m2"] == pytest.approx(R_M * 80 * dth * 0.4, rel=1e-9)
    t0, z0, t1, z1 = reg["bbox"]
    assert t0 > t1
    assert t0 == pytest.approx(770 * dth)
    assert t1 == pytest.approx(50 * dth)
    assert (z0, z1) == pytest.approx((1.3, 1.7))
    # the centroid of columns 770..849 (unrolled) is column 810 -> 10 past theta = 0
    assert reg["centroid_theta_rad"] == pytest.approx(10 * dth, abs=1e-12)
    for band_cols in (50, 130, 799):
        assert regions_of_map(d, grid, RegionRule(0.05, 2, 0.01), cylinder(),
                              band_cols=band_cols) == regs


def test_ring_round_the_wall_and_a_long_one_that_is_not():
    grid = make_grid(80, 500)
    d = healthy_map(80, 500, seed=12)
    d[10:20, :] = 0.07                       # a ring
    d[40:50, 5:495] = -0.07                  # round but not closed
    rule = RegionRule(0.05, 1, 0.0)
    regs = regions_of_map(d, grid, rule, cylinder())
    ring = by_kind(regs, "wearing")[0]
    band = by_kind(regs, "scaffolding")[0]
    assert ring["bbox"][0] == 0.0
    assert ring["bbox"][2] == TWO_PI
    assert ring["area_m2"] == pytest.approx(R_M * TWO_PI * 0.1, rel=1e-9)
    assert band["bbox"][0] == pytest.approx(5 * grid.pixel_theta_rad)
    assert band["bbox"][2] == pytest.approx(495 * grid.pixel_theta_rad)
    assert band["centroid_theta_rad"] == pytest.approx(math.pi)
    for band_cols in (7, 64, 250):
        assert regions_of_map(d, grid, rule, cylinder(), band_cols=band_cols) == regs


def test_min_area_drops_small_regions():
    grid = make_grid(100, 1000)
    d = healthy_map(100, 1000, seed=13)
    d[10:40, 100:200] = 0.08          # ~0.057 m^2
    d[60:65, 500:505] = 0.08          # ~0.00047 m^2
    d[70:72, 800:801] = -0.09         # 2 px
    rule = RegionRule(0.05, 1, 0.0)
    assert len(regions_of_map(d, grid, rule, cylinder())) == 3
    regs = regions_of_map(d, grid, RegionRule(0.05, 1, 0.01), cylinder())
    assert [r["n_pixels"] for r in regs] == [3000]
    assert regions_of_map(d, grid, RegionRule(0.05, 1, 1.0), cylinder()) == []


def test_ids_follow_volume():
    grid = make_grid(100, 1000)
    d = healthy_map(100, 1000, seed=14)
    d[10:20, 100:200] = 0.08
    d[30:60, 300:400] = -0.06
    d[70:90, 600:700] = 0.09
    regs = regions_of_map(d, grid, RegionRule(0.05, 1, 0.0), cylinder())
    vols = [r["volume_m3"] for r in regs]
    assert vols == sorted(vols, reverse=True)
    assert [r["id"] for r in regs] == [1, 2, 3]


# ----------------------------------------------------------------------------- exact merges
@pytest.mark.parametrize("seed", range(3))
def test_band_split_equals_whole_map_exactly(seed):
    n_z, n_theta = 240, 2300
    grid = make_grid(n_z, n_theta, pixel_z_m=0.005)
    d = random_map(100 + seed, n_z, n_theta)
    rng = np.random.default_rng(seed)
    d[rng.random(d.shape) < 0.2] = np.nan
    rule = RegionRule(0.05, 3, 0.0005)
    whole = regions_of_map(d, grid, rule, wavy)
    assert len(whole) >= 3
    for band_cols in (97, 512, 333, 2299, 1150):
        assert regions_of_map(d, grid, rule, wavy, band_cols=band_cols) == whole


@pytest.mark.parametrize("seed", range(24))
def test_matches_the_naive_reference(seed):
    rng = np.random.default_rng(seed)
    n_z, n_theta = int(rng.integers(12, 26)), int(rng.integers(20, 44))
    grid = make_grid(n_z, n_theta, pixel_z_m=0.05)
    d = random_map(seed, n_z, n_theta)
    rule = RegionRule(0.05, int(rng.integers(0, 3)), 0.0)
    want = [r for kind in KINDS for r in naive_regions(d, grid, rule, wavy, kind)]
    for band_cols in (None, int(rng.integers(1, n_theta))):
        got = regions_of_map(d, grid, rule, wavy, band_cols=band_cols)
        assert_same_regions(got, want)


def sparse_map(seed: int, n_z: int, n_theta: int) -> np.ndarray:
    """Healthy noise with deterioration in two row windows far apart, NaN columns running from
    one window to the other (holes across the rows between them) and scattered NaN."""
    rng = np.random.default_rng(seed)
    d = rng.normal(0.0, 0.01, (n_z, n_theta))
    for r0 in (int(rng.integers(2, 8)), n_z - int(rng.integers(8, 14))):
        for _ in range(int(rng.integers(1, 4))):
            c0 = int(rng.integers(0, n_theta))
            h, w = int(rng.integers(1, 5)), int(rng.integers(2, n_theta // 2))
            cols = np.arange(c0, c0 + w) % n_theta
            d[r0:r0 + h, cols] += rng.choice([-1, 1]) * rng.uniform(0.06, 0.12)
    for _ in range(int(rng.integers(1, 4))):
        c = int(rng.integers(0, n_theta))
        d[int(rng.integers(4, 10)):n_z - int(rng.integers(5, 12)), c:c + int(rng.integers(1, 3))] = np.nan
    d[rng.random(d.shape) < rng.uniform(0.0, 0.3)] = np.nan
    return d.astype(np.float32)


@pytest.mark.parametrize("seed", range(10))
def test_sparse_rows_match_the_naive_reference(seed):
    """Maps whose deterioration leaves most rows far from any past-depth pixel: the classes are
    then found on the active row runs only (``active_row_runs``), which must change nothing."""
    rng = np.random.default_rng(seed)
    n_z, n_theta = int(rng.integers(56, 72)), int(rng.integers(16, 30))
    grid = make_grid(n_z, n_theta, pixel_z_m=0.05)
    d = sparse_map(seed, n_z, n_theta)
    rule = RegionRule(0.05, int(rng.integers(1, 3)), 0.0)
    runs = [active_row_runs(np.isfinite(d) & (sign * d >= 0.05), rule.gap_px)
            for sign in (1, -1)]
    assert any(sum(b - a for a, b in r) < n_z for r in runs), "the sparse path is not taken"
    want = [r for kind in KINDS for r in naive_regions(d, grid, rule, wavy, kind)]
    for band_cols in (None, int(rng.integers(1, n_theta))):
        got = regions_of_map(d, grid, rule, wavy, band_cols=band_cols)
        assert_same_regions(got, want)


def _same(a, b, name=""):
    """Equal BandPartials (or their fields), arrays element for element."""
    if dataclasses.is_dataclass(a) and not isinstance(a, type):
        assert type(a) is type(b), name
        for f in dataclasses.fields(a):
            _same(getattr(a, f.name), getattr(b, f.name), f"{name}.{f.name}")
    elif isinstance(a, np.ndarray):
        np.testing.assert_array_equal(a, b, err_msg=name)
    elif isinstance(a, tuple) and not hasattr(a, "_fields"):
        assert len(a) == len(b), name
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _same(x, y, f"{name}[{i}]")
    elif hasattr(a, "_fields"):
        for f in a._fields:
            _same(getattr(a, f), getattr(b, f), f"{name}.{f}")
    else:
        assert a == b, name


@pytest.mark.parametrize("seed", range(6))
def test_skipped_rows_change_no_partial(monkeypatch, seed):
    """The footprint and hole passes skip the rows ``label_band`` flags as holding neither;
    with every row scanned (``rows=None``) each band's partials must be the same."""
    import furnace_wall.tasks.regions.measures as regions_mod

    rng = np.random.default_rng(100 + seed)
    n_z, n_theta = int(rng.integers(56, 72)), int(rng.integers(16, 30))
    grid = make_grid(n_z, n_theta, pixel_z_m=0.05)
    d = sparse_map(seed, n_z, n_theta)
    rule = RegionRule(0.05, int(rng.integers(1, 3)), 0.0)
    width = int(rng.integers(3, n_theta))
    blocks = [(c0, d[:, halo_columns(c0, c1, rule.halo, n_theta)])
              for c0, c1 in band_layout(n_theta, width)]
    fast = [band_partials(b, col0=c0, grid=grid, rule=rule, kind=k, evaluate=wavy)
            for c0, b in blocks for k in KINDS]
    skipped = [label_band(b, halo=rule.halo, sign=s, min_depth_m=0.05, gap_px=rule.gap_px).rows
               for _c0, b in blocks for s in KINDS.values()]
    assert any((r == 0).any() for r in skipped), "no row is skipped"
    real = regions_mod.label_band
    monkeypatch.setattr(regions_mod, "label_band", lambda *a, **k: real(*a, **k)._replace(rows=None))
    slow = [band_partials(b, col0=c0, grid=grid, rule=rule, kind=k, evaluate=wavy)
            for c0, b in blocks for k in KINDS]
    for got, want in zip(fast, slow, strict=True):
        _same(got, want)


@pytest.mark.parametrize("gap_px", [1, 2, 3])
def test_classes_on_active_runs_equal_the_whole_band(monkeypatch, gap_px):
    """``label_band`` classifies the active row runs only; every class (and so every label and
    hole) must be the one the whole band gives, also where NaN leaves healthy pixels far away."""
    import furnace_wall.tasks.regions.labelling as regions_mod

    rng = np.random.default_rng(gap_px)
    halo = 2 * gap_px
    blocks = []
    for _ in range(40):
        n_z, w = int(rng.integers(40, 90)), int(rng.integers(6, 20)) + 2 * halo
        d = rng.normal(0.0, 0.01, (n_z, w))
        for _ in range(int(rng.integers(1, 3))):
            # a blob past the depth inside a NaN zone reaching 0..3 g + 2 rows above and
            # below it across the whole width: its healthy neighbours are straight up or down
            r, c = int(rng.integers(8, n_z - 12)), int(rng.integers(0, w))
            h = int(rng.integers(1, 4))
            above, below = (int(x) for x in rng.integers(0, 3 * gap_px + 3, 2))
            d[max(0, r - above):r + h + below, :] = np.nan
            d[r:r + h, c:c + int(rng.integers(1, 4))] = 0.08
        d[rng.random(d.shape) < rng.uniform(0.0, 0.4)] = np.nan
        blocks.append(d.astype(np.float32))
    fast = [label_band(b, halo=halo, sign=1, min_depth_m=0.05, gap_px=gap_px) for b in blocks]
    sparse = sum(sum(b - a for a, b in active_row_runs((np.nan_to_num(x) >= 0.05), gap_px))
                 < x.shape[0] for x in blocks)
    assert sparse >= 20, "too few blocks take the sparse path"
    monkeypatch.setattr(regions_mod, "active_row_runs", lambda mask, g: [(0, mask.shape[0])])
    for b, got in zip(blocks, fast, strict=True):
        want = label_band(b, halo=halo, sign=1, min_depth_m=0.05, gap_px=gap_px)
        for name in ("labels", "observed", "filled", "holes", "hole_bad"):
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
        assert (got.n, got.n_holes) == (want.n, want.n_holes)


def test_active_row_runs_are_the_dilated_rows():
    rng = np.random.default_rng(4)
    for shape, g in [((200, 9), 1), ((90, 4), 3), ((40, 5), 2), ((7, 3), 4)]:
        mask = np.zeros(shape, np.uint8)
        mask[rng.integers(0, shape[0], 3), rng.integers(0, shape[1], 3)] = 1
        want = ndimage.binary_dilation(mask.any(axis=1), iterations=3 * g + 2)
        got = np.zeros(shape[0], bool)
        runs = active_row_runs(mask, g)
        for a, b in runs:
            assert not got[a:b].any()
            got[a:b] = True
        np.testing.assert_array_equal(got, want)
        # runs are separated by at least one inactive row
        assert all(b1 < a2 for (_, b1), (a2, _) in zip(runs, runs[1:], strict=False))
    assert active_row_runs(np.zeros((5, 5), np.uint8), 2) == []


def test_merge_checks_its_input():
    grid = make_grid(20, 30)
    d = healthy_map(20, 30)
    rule = RegionRule(0.05, 1, 0.0)
    parts = [band_partials(d[:, halo_columns(c0, c1, rule.halo, 30)], col0=c0, grid=grid,
                           rule=rule, kind="wearing", evaluate=cylinder())
             for c0, c1 in band_layout(30, 10)]
    assert merge_partials(parts, grid, rule) == []
    with pytest.raises(ValueError, match="tile"):
        merge_partials(parts[:1] + parts[2:], grid, rule)
    with pytest.raises(ValueError, match="end"):
        merge_partials(parts[:2], grid, rule)
    with pytest.raises(ValueError, match="kind"):
        band_partials(d, col0=0, grid=grid, rule=rule, kind="rust", evaluate=cylinder())


# ----------------------------------------------------------------------------- fast kernels
def test_chessboard_distance_matches_a_brute_force_minimum():
    rng = np.random.default_rng(21)
    for shape, p, cap in [((13, 29), 0.05, 4), ((31, 7), 0.01, 9), ((1, 17), 0.2, 3),
                          ((9, 1), 0.2, 2), ((6, 6), 0.0, 5), ((20, 20), 1.0, 1),
                          ((11, 14), 0.03, 300)]:
        m = rng.random(shape) < p
        src = np.argwhere(m)
        want = np.full(shape, cap, dtype=np.int64)
        for r, c in np.ndindex(*shape):
            if src.size:
                d = np.max(np.abs(src - (r, c)), axis=1).min()
                want[r, c] = min(int(d), cap)
        got = chessboard_distance(m, cap)
        assert got.dtype == np.uint16
        np.testing.assert_array_equal(got, want)


def test_holes_across_band_borders_match_the_naive_reference():
    """A region with NaN holes inside it that cross band borders (filled), and NaN channels
    that cross band borders and reach healthy wall, or the top row, only in another band (not
    filled): every band width gives the naive reference's regions."""
    n_z, n_theta = 40, 90
    grid = make_grid(n_z, n_theta, pixel_z_m=0.05)
    d = healthy_map(n_z, n_theta, seed=9, noise_m=0.005)
    d[5:35, 10:80] = 0.08
    d[10:16, 15:70] = np.nan      # a long hole: enclosed, crosses many band borders
    d[20:30, 30:33] = np.nan      # a small enclosed hole
    d[24:27, 33:76] = np.nan      # a channel out to the healthy wall at column 80
    d[24:27, 76:80] = np.nan
    d[0:9, 50:53] = np.nan        # a channel from the top row down into the region
    d[30:33, 60:62] = np.nan      # a small hole touching the region's lower rim
    d[8:12, 0:4] = np.nan         # NaN across theta = 0 next to healthy wall
    for gap in (0, 1, 2):
        rule = RegionRule(0.05, gap, 0.0)
        want = [r for kind in KINDS for r in naive_regions(d, grid, rule, cylinder(), kind)]
        assert any(r["n_filled"] > 0 for r in want) or gap == 0
        for band_cols in (None, 1, 7, 16, 45, 89):
            got = regions_of_map(d, grid, rule, cylinder(), band_cols=band_cols)
            assert_same_regions(got, want)
