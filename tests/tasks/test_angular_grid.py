"""An equal-angle grid rebuilt from point directions: the simulator-like truth's cells come back
(up to where the grid starts), across the azimuth seam, and clouds that are no grid are refused."""

from __future__ import annotations

import math

import numpy as np
import pytest

from furnace_wall.tasks.angular_grid import (
    NotAGrid,
    circle_lines,
    estimate_step,
    grid_cells,
    grid_from_extents,
    lattice_index,
    scanner_angles,
)


def scan_points(cols, rows, *, az_start=0.0, az_span=2 * math.pi, full=True, drop=0.2,
                seed=0, jitter=1e-7):
    """Scanner-frame points of an equal-angle grid (columns by azimuth, rows by zenith), some
    returns missing, each with its true (column, row)."""
    rng = np.random.default_rng(seed)
    step = az_span / cols if full else az_span / (cols - 1)
    az = az_start + np.arange(cols) * step
    ze = np.linspace(math.radians(20), math.radians(150), rows)
    a, z = np.meshgrid(az, ze, indexing="ij")
    c, r = np.meshgrid(np.arange(cols), np.arange(rows), indexing="ij")
    a = a + rng.normal(scale=jitter, size=a.shape)
    z = z + rng.normal(scale=jitter, size=z.shape)
    rng_m = rng.uniform(2, 12, size=a.shape)
    xyz = np.stack([rng_m * np.sin(z) * np.cos(a), rng_m * np.sin(z) * np.sin(a),
                    rng_m * np.cos(z)], axis=-1)
    keep = rng.random(a.shape) > drop
    return xyz[keep], c[keep], r[keep]


def rebuild(xyz):
    az, el = scanner_angles(*xyz.T)
    sa, pa = estimate_step(az, circular=True, what="azimuth")
    se, pe = estimate_step(el, circular=False, what="elevation")
    kc, off_c = lattice_index(az, sa, pa, circular=True)
    kr, off_r = lattice_index(el, se, pe, circular=False)
    assert not (off_c | off_r).any()
    occ = np.zeros(circle_lines(sa), bool)
    occ[kc] = True
    grid = grid_from_extents(sa, pa, occ, se, pe, int(kr.min()), int(kr.max()))
    col, row, off = grid_cells(az, el, grid, circle_lines(sa))
    assert not off.any()
    return grid, col, row


def test_a_full_turn_comes_back_cell_for_cell():
    cols, rows = 360, 120
    xyz, c, r = scan_points(cols, rows)
    grid, col, row = rebuild(xyz)
    assert (grid.columns, grid.rows) == (cols, rows)
    assert math.isclose(grid.azimuth_step_rad, 2 * math.pi / cols, rel_tol=1e-6)
    # the seam may fall anywhere on a full turn: one cyclic shift for every point
    shift = (col - c) % cols
    assert np.unique(shift).size == 1
    np.testing.assert_array_equal(row, r)  # row 0 is the highest, as the truth's zenith order


def test_a_partial_scan_across_the_seam_keeps_its_columns_in_order():
    cols, rows = 101, 40
    xyz, c, r = scan_points(cols, rows, az_start=math.radians(-50), az_span=math.radians(100),
                            full=False, seed=1)
    grid, col, row = rebuild(xyz)
    assert (grid.columns, grid.rows) == (cols, rows)
    np.testing.assert_array_equal(col, c)  # no break at azimuth 0
    np.testing.assert_array_equal(row, r)
    assert math.isclose(grid.azimuth0_rad, math.radians(310), abs_tol=1e-5)


def test_two_stations_merged_are_no_grid():
    a, _, _ = scan_points(200, 80, seed=2)
    b, _, _ = scan_points(200, 80, seed=3)
    merged = np.concatenate([a, b + np.array([1.3, -0.4, 0.2])])
    with pytest.raises(NotAGrid):
        rebuild(merged)


def test_a_random_cloud_is_no_grid():
    pts = np.random.default_rng(4).normal(size=(5000, 3))
    az, _ = scanner_angles(*pts.T)
    with pytest.raises(NotAGrid, match="lines of equal angle"):
        estimate_step(az, circular=True, what="azimuth")


def test_too_few_points_are_refused():
    with pytest.raises(NotAGrid, match="too few"):
        estimate_step(np.arange(5.0), circular=False, what="elevation")
