"""Tests of the change kernels (furnace_wall.tasks.change) against naive loops."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import t as student_t

from furnace_wall.tasks.change import (
    ChangeGrid,
    cell_moments,
    change_from_moments,
    excess_spread,
    mean_var,
    years_between,
)

GRID = ChangeGrid(z_min_m=1.0, n_z=7, n_theta=11, cell_z_m=0.3, cell_theta_rad=2 * math.pi / 11)


def test_cell_index_matches_a_naive_search():
    rng = np.random.default_rng(0)
    theta = rng.uniform(-1, 8, 500)
    z = rng.uniform(0.5, 3.6, 500)
    got = GRID.cell_index(theta, z)
    for t, zz, g in zip(theta, z, got, strict=True):
        want = -1
        for i in range(GRID.n_z):
            for j in range(GRID.n_theta):
                t0 = j * GRID.cell_theta_rad
                z0 = GRID.z_min_m + i * GRID.cell_z_m
                if t0 <= t % (2 * math.pi) < t0 + GRID.cell_theta_rad and z0 <= zz < z0 + GRID.cell_z_m:
                    want = i * GRID.n_theta + j
        assert g == want


def test_moments_and_change_match_naive_statistics():
    rng = np.random.default_rng(1)
    n = 4000
    theta, z = rng.uniform(0, 2 * math.pi, n), rng.uniform(1.0, 3.1, n)
    cell = GRID.cell_index(theta, z)
    db = rng.normal(0.0, 0.003, n)
    dc = rng.normal(0.0, 0.003, n) + np.where(cell % 5 == 0, 0.02, 0.0)
    dc[:20] = 0.5                                   # not this wall: past the gate
    mb = cell_moments(cell, db, GRID.n_cells, 0.3)
    mc = cell_moments(cell, dc, GRID.n_cells, 0.3)
    change, lod, sig = change_from_moments(mb, mc, 0.001, student=False)
    change_t, lod_t, _sig_t = change_from_moments(mb, mc, 0.001)
    for k in range(GRID.n_cells):
        b = db[(cell == k) & (np.abs(db) < 0.3)]
        c = dc[(cell == k) & (np.abs(dc) < 0.3)]
        if min(b.size, c.size) < 4:
            assert np.isnan(change[k]) and not sig[k]
            continue
        want = c.mean() - b.mean()
        want_lod = 1.96 * math.sqrt(b.var(ddof=1) / b.size + c.var(ddof=1) / c.size) + 0.001
        assert change[k] == pytest.approx(want, abs=1e-12)
        assert lod[k] == pytest.approx(want_lod, rel=1e-9)
        assert sig[k] == (abs(want) > want_lod)
        ub, uc = b.var(ddof=1) / b.size, c.var(ddof=1) / c.size
        dof = (ub + uc) ** 2 / (ub**2 / (b.size - 1) + uc**2 / (c.size - 1))
        assert lod_t[k] == pytest.approx(student_t.ppf(0.975, dof) * math.sqrt(ub + uc) + 0.001,
                                         rel=1e-9)
        assert change_t[k] == change[k]
    # the 2 cm change is found in every cell that has it, the others stay mostly quiet
    has = (np.arange(GRID.n_cells) % 5 == 0) & np.isfinite(change)
    assert sig[has].all()
    assert sig[~has & np.isfinite(change)].mean() < 0.2


def test_mean_var_needs_min_points():
    m = cell_moments(np.array([0, 0, 0, 1, 1, 1, 1]), np.array([1.0, 2, 3, 1, 1, 1, 5]) * 1e-3,
                     2, 0.3)
    mean, var, n = mean_var(m, min_points=4)
    assert np.isnan(mean[0]) and n[0] == 3
    assert mean[1] == pytest.approx(2e-3)
    assert var[1] == pytest.approx(np.var([1, 1, 1, 5], ddof=1) * 1e-6)


def test_excess_spread_finds_a_shared_error_past_the_noise():
    """Every cell's change carries an extra 1.5 mm Gaussian error besides its points' noise:
    the excess spread says 1.5 mm (within 10 %); with no extra error it says about 0."""
    rng = np.random.default_rng(2)
    n_cells, per = 20_000, 12
    cell = np.repeat(np.arange(n_cells), per)
    for extra, want in ((0.0015, 0.0015), (0.0, 0.0)):
        db = rng.normal(0, 0.003, cell.size)
        dc = rng.normal(0, 0.003, cell.size) + np.repeat(rng.normal(0, 1, n_cells), per) * extra
        got = excess_spread(cell_moments(cell, db, n_cells, 0.3),
                            cell_moments(cell, dc, n_cells, 0.3))
        assert got == pytest.approx(want, abs=0.15 * 0.0015)


def test_years_between():
    assert years_between("2024-05-01", "2026-05-01") == pytest.approx(730 / 365.25)


def test_plan_grid_cells_are_about_square():
    g = ChangeGrid.plan(0.0, 10.0, 5.0, 0.05)
    assert g.n_z == 200
    assert g.cell_theta_rad * 5.0 == pytest.approx(0.05, rel=0.01)
    with pytest.raises(ValueError, match="not positive"):
        ChangeGrid.plan(0.0, 1.0, 1.0, 0.0)
