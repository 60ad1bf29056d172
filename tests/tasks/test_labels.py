"""The label image of the regions against the regions' own numbers, band by band."""

from __future__ import annotations

import math

import numpy as np

from furnace_wall.tasks.labels import region_labels, region_reach
from furnace_wall.tasks.regions import RegionGrid, RegionRule, regions_of_map
from tests.pipeline.test_regions_stage import (
    N_THETA,
    N_Z,
    PIXEL_Z_M,
    Z_MIN_M,
    cylinder_surface,
    difference_map,
)

GRID = RegionGrid(N_Z, N_THETA, Z_MIN_M, PIXEL_Z_M, 2 * math.pi / N_THETA)
RULE = RegionRule(0.05, 3, 0.01)


def labels_by_bands(d: np.ndarray, records: list[dict], width: int) -> np.ndarray:
    reach = region_reach(records, GRID, RULE)
    parts = []
    for c0 in range(0, N_THETA, width):
        c1 = min(c0 + width, N_THETA)
        cols = np.arange(c0 - reach - RULE.halo, c1 + reach + RULE.halo) % N_THETA
        parts.append(region_labels(d[:, cols], col0=c0, reach=reach, grid=GRID, rule=RULE,
                                   records=records))
    return np.concatenate(parts, axis=1)


def test_each_id_covers_its_regions_footprint():
    d = difference_map()
    records = [dict(r) for r in regions_of_map(d, GRID, RULE, cylinder_surface().evaluate)]
    assert len(records) == 3
    labels = labels_by_bands(d, records, N_THETA)
    for r in records:
        mine = labels == r["id"]
        # the exact sums' pixel counts: observed past the depth plus the filled ones
        assert int(mine.sum()) == r["n_pixels"] + r["n_filled"]
        sign = 1 if r["kind"] == "wearing" else -1
        assert int((mine & (sign * d >= 0.05)).sum()) == r["n_pixels"]
        assert np.isnan(d[mine & ~(sign * d >= 0.05)]).all()
    # the hole inside the first wearing patch is part of it; the 2 x 2 patch is no region
    hole = next(r for r in records if r["n_filled"] == 300)
    assert (labels[70:80, 230:260] == hole["id"]).all()
    assert (labels[10:12, 900:902] == 0).all()
    assert set(np.unique(labels)) == {0, *(r["id"] for r in records)}


def test_bands_give_the_whole_maps_labels():
    d = difference_map()
    records = [dict(r) for r in regions_of_map(d, GRID, RULE, cylinder_surface().evaluate)]
    whole = labels_by_bands(d, records, N_THETA)
    for width in (128, 384, 640):
        np.testing.assert_array_equal(labels_by_bands(d, records, width), whole)
