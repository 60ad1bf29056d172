"""Regions across campaigns: label look-ups, the frame change, matching and the statuses,
against hand-built label images and naive statistics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from furnace_wall.tasks.frame import AxisFrame
from furnace_wall.tasks.region_change import (
    Epoch,
    LabelGrid,
    bbox_pixels,
    footprint_stats,
    labelled_pixels,
    match_record,
    match_regions,
    overlaps,
    paint,
    status_of,
    summary_counts,
    to_baseline,
    track_regions,
)

N_Z, N_T = 60, 240
GRID = LabelGrid(N_Z, N_T, 0.005, 0.01, 0.5 * 2 * math.pi / N_T, 2 * math.pi / N_T)


def _image(boxes):
    img = np.zeros((N_Z, N_T), dtype=np.int64)
    for rid, (r0, r1, c0, c1) in boxes.items():
        img[r0:r1, c0:c1] = rid
    return img


def _records(boxes, kinds):
    return [{"id": rid, "kind": kinds[rid]} for rid in boxes]


def test_lookup_finds_each_pixel_and_wraps_theta():
    img = _image({1: (10, 20, 0, 5), 2: (30, 40, 235, 240)})
    ids, theta, z = labelled_pixels(img, GRID)
    assert np.array_equal(GRID.lookup(img, theta, z), ids)
    # theta past 2 pi and below 0 land on the same columns
    assert np.array_equal(GRID.lookup(img, theta + 2 * math.pi, z), ids)
    assert np.array_equal(GRID.lookup(img, theta - 2 * math.pi, z), ids)
    # outside the image in z: no region
    assert np.all(GRID.lookup(img, theta, z + 10.0) == 0)


def test_bbox_pixels_cross_theta_zero():
    t0, t1 = 2 * math.pi - 0.05, 0.05
    th, z = bbox_pixels({"bbox": [t0, 0.1, t1, 0.2]}, GRID)
    assert th.size > 0
    inside = (th >= t0) | (th <= t1)
    assert np.all(inside) and np.all((z >= 0.1) & (z <= 0.2))
    naive = sum(1 for t in GRID.centres()[1] if t >= t0 or t <= t1) * sum(
        1 for v in GRID.centres()[0] if 0.1 <= v <= 0.2)
    assert th.size == naive


def test_to_baseline_of_a_turn_about_the_axis_shifts_theta():
    frame = AxisFrame.vertical(1.0, -2.0)
    alpha, beta = 0.01, 0.03
    c, s = math.cos(alpha), math.sin(alpha)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    p = np.array([1.0, -2.0, 0.0])
    tr = np.eye(4)
    tr[:3, :3] = rot
    tr[:3, 3] = p - rot @ p + [0.0, 0.0, beta]
    theta = np.array([0.1, 3.0, 6.2])
    z = np.array([0.5, 1.0, 2.0])
    th, zz = to_baseline(theta, z, np.full(3, 2.0), frame, tr, frame)
    np.testing.assert_allclose(th, np.mod(theta + alpha, 2 * math.pi), atol=1e-12)
    np.testing.assert_allclose(zz, z + beta, atol=1e-12)


def test_matching_new_repaired_split_and_kind():
    base_boxes = {1: (10, 20, 10, 30), 2: (30, 40, 50, 60), 3: (45, 55, 100, 120),
                  4: (5, 15, 200, 210)}
    kinds_b = {1: "wearing", 2: "scaffolding", 3: "wearing", 4: "wearing"}
    # current: 1 grown wider, 2 gone (repaired), 3 split in two, 4 overlapped by a
    # scaffolding region (another kind: not the same region), one new region
    cur_boxes = {1: (9, 22, 8, 34), 2: (45, 55, 100, 109), 3: (45, 55, 111, 120),
                 4: (5, 15, 200, 210), 5: (50, 58, 170, 180)}
    kinds_c = {1: "wearing", 2: "wearing", 3: "wearing", 4: "scaffolding", 5: "wearing"}
    img_b, img_c = _image(base_boxes), _image(cur_boxes)
    ids, theta, z = labelled_pixels(img_c, GRID)
    over = overlaps(ids, GRID.lookup(img_b, theta, z))
    pix_b = {k: int((img_b == k).sum()) for k in base_boxes}
    pix_c = {k: int((img_c == k).sum()) for k in cur_boxes}
    # the overlap counts against a naive pixel-by-pixel count
    for (c, b), n in over.items():
        assert n == int(((img_c == c) & (img_b == b)).sum())
    pairs = match_regions(_records(base_boxes, kinds_b), _records(cur_boxes, kinds_c), over,
                          pix_c, pix_b)
    assert pairs == [(1, 1), (3, 2), (3, 3), (0, 4), (0, 5), (2, 0), (4, 0)]


def test_a_small_overlap_is_not_a_match():
    img_b = _image({1: (10, 30, 10, 40)})
    img_c = _image({1: (29, 40, 39, 60)})  # one pixel of 220 in common
    ids, theta, z = labelled_pixels(img_c, GRID)
    over = overlaps(ids, GRID.lookup(img_b, theta, z))
    assert over == {(1, 1): 1}
    pairs = match_regions([{"id": 1, "kind": "wearing"}], [{"id": 1, "kind": "wearing"}], over,
                          {1: int((img_c > 0).sum())}, {1: int((img_b > 0).sum())})
    assert pairs == [(0, 1), (1, 0)]


def test_footprint_stats_against_naive_sums():
    rng = np.random.default_rng(3)
    n = 50
    change = rng.normal(0.004, 0.002, n)
    change[7] = np.nan
    change[12] = 0.2  # a stray cell: a pipe's point
    var = rng.uniform(1e-7, 4e-7, n)
    reg = rng.uniform(5e-4, 9e-4, n)
    area = rng.uniform(0.002, 0.003, n)
    cells = np.array([1, 2, 3, 7, 7, 10, 11, 12, 13, 14, -1])  # repeats count once, -1 never
    s = footprint_stats(cells, change, var, reg, area, -1.0)
    use = [1, 2, 3, 10, 11, 13, 14]
    g = -change[use]
    assert s["cells"] == 7
    assert s["growth_mean_m"] == pytest.approx(g.mean())
    assert s["growth_max_m"] == pytest.approx(g.max())
    assert s["growth_volume_m3"] == pytest.approx(float((g * area[use]).sum()))
    se = max(math.sqrt(var[use].sum()) / 7, float(np.std(g, ddof=1)) / math.sqrt(7))
    assert s["growth_lod_m"] == pytest.approx(1.96 * se + float(np.median(reg[use])))
    # noise larger than the spread: the noise sets the level
    quiet = np.full(n, 0.003)
    q = footprint_stats(np.arange(20), quiet, np.full(n, 1e-5), np.zeros(n), area, 1.0)
    assert q["growth_lod_m"] == pytest.approx(1.96 * math.sqrt(20 * 1e-5) / 20)
    empty = footprint_stats(np.array([7]), change, var, reg, area, 1.0)
    assert empty["cells"] == 0 and math.isnan(empty["growth_mean_m"])


def test_status_and_record():
    assert status_of(0, 3, 0.01, 0.001) == "new"
    assert status_of(2, 0, -0.01, 0.001) == "repaired"
    assert status_of(2, 3, 0.002, 0.001) == "grown"
    assert status_of(2, 3, -0.002, 0.001) == "shrunk"
    assert status_of(2, 3, 0.0009, 0.001) == "stable"
    assert status_of(2, 3, math.nan, math.nan) == "unmeasured"
    b = {"id": 2, "kind": "wearing", "area_m2": 0.5, "max_depth_m": 0.03, "mean_depth_m": 0.01,
         "volume_m3": 0.004}
    c = {"id": 5, "kind": "wearing", "area_m2": 0.6, "max_depth_m": 0.04, "mean_depth_m": 0.012,
         "volume_m3": 0.006}
    stats = {"cells": 9, "growth_mean_m": 0.005, "growth_max_m": 0.01,
             "growth_volume_m3": 0.002, "growth_lod_m": 0.001}
    row = match_record(1, b, c, stats, (1.0, 2.0), 0.8)
    assert row["status"] == "grown" and (row["baseline_id"], row["current_id"]) == (2, 5)
    assert row["area_change_m2"] == pytest.approx(0.1)
    assert row["max_depth_change_m"] == pytest.approx(0.01)
    assert row["volume_change_m3"] == pytest.approx(0.002)
    new = match_record(2, None, c, stats, (1.0, 2.0), math.nan)
    assert new["status"] == "new" and math.isnan(new["area_baseline_m2"])
    assert new["area_change_m2"] == pytest.approx(0.6)
    assert summary_counts([row, new]) == {"new": 1, "grown": 1, "stable": 0, "shrunk": 0,
                                          "repaired": 0, "unmeasured": 0}


def _epoch(boxes, kinds):
    img = _image(boxes)
    ids, theta, z = labelled_pixels(img, GRID)
    foot = {rid: (theta[ids == rid], z[ids == rid]) for rid in boxes}
    return Epoch(_records(boxes, kinds), foot)


def test_paint_is_the_label_image_back():
    img = _image({1: (10, 20, 0, 5), 2: (30, 40, 235, 240)})
    ids, theta, z = labelled_pixels(img, GRID)
    assert np.array_equal(paint(GRID, theta, z, ids), img)


def test_tracks_follow_regions_through_epochs():
    w = {i: "wearing" for i in range(1, 9)}
    e0 = _epoch({1: (10, 20, 10, 30), 2: (30, 40, 50, 60)}, w)
    # 1 grows (renumbered 2), 2 is gone, a new one (1) appears
    e1 = _epoch({2: (9, 22, 8, 34), 1: (45, 55, 100, 120)}, w)
    # the new one splits: the larger part (3) continues its track, the smaller (4) starts one
    e2 = _epoch({1: (9, 22, 8, 34), 3: (45, 55, 100, 112), 4: (45, 55, 114, 120)}, w)
    tracks = track_regions([e0, e1, e2], GRID)
    assert tracks[0] == {1: 1, 2: 2}
    assert tracks[1] == {2: 1, 1: 3}
    assert tracks[2] == {1: 1, 3: 3, 4: 4}
