"""The B-spline surfaces against scipy splines on knot vectors built here from the grid's
definition (periodic uniform in theta, clamped uniform in z), never from the module's own knots.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.interpolate import BSpline

from furnace_wall.tasks.surfaces.bspline import BSplineRegion, BSplineSurface
from furnace_wall.tasks.surfaces.spline_basis import (
    SplineGrid,
    accumulate_moments,
    evaluate_spline,
    normal_equations,
    vector_from_control,
)

TWO_PI = 2.0 * math.pi


def periodic_knots(n_theta: int) -> np.ndarray:
    """Uniform knots (j - 3) h, h = 2 pi / n_theta, j = 0 .. n_theta + 6: basis function j
    spans [(j - 3) h, (j + 1) h] and is centred on (j - 1) h, so it is control point
    (j - 1) mod n_theta; [0, 2 pi) is covered by the full set of four on every span."""
    return np.array([(j - 3) * TWO_PI / n_theta for j in range(n_theta + 7)])


def clamped_knots(n_z: int, z_min: float, z_max: float) -> np.ndarray:
    """z_min and z_max each four times, the n_z - 1 interior knots evenly between."""
    inner = [z_min + (z_max - z_min) * i / n_z for i in range(1, n_z)]
    return np.array([z_min] * 4 + inner + [z_max] * 4)


def scipy_surface(n_theta: int, n_z: int, z_min: float, z_max: float, ctrl: np.ndarray,
                  theta: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """S, dS/dtheta, dS/dz of sum_ik ctrl[i, k] B_i(theta) C_k(z), by scipy's BSpline."""
    kt = periodic_knots(n_theta)
    kz = clamped_knots(n_z, z_min, z_max)
    x = np.mod(theta, TWO_PI)
    s = np.zeros_like(x)
    s_t = np.zeros_like(x)
    s_z = np.zeros_like(x)
    for k in range(n_z + 3):
        c_theta = ctrl[(np.arange(n_theta + 3) - 1) % n_theta, k]
        around = BSpline(kt, c_theta, 3, extrapolate=False)
        unit = np.zeros(n_z + 3)
        unit[k] = 1.0
        along = BSpline(kz, unit, 3, extrapolate=True)  # the end spans' polynomials beyond
        a, a_t = around(x), around.derivative()(x)
        b, b_z = along(z), along.derivative()(z)
        s += a * b
        s_t += a_t * b
        s_z += a * b_z
    return s, s_t, s_z


GRIDS = [(4, 1, 0.0, 1.0), (5, 3, -1.0, 2.5), (8, 8, 1.0, 7.0), (11, 2, 3.0, 3.4)]


@pytest.mark.parametrize(("n_theta", "n_z", "z_min", "z_max"), GRIDS)
def test_the_grid_knots_are_the_uniform_ones(n_theta, n_z, z_min, z_max) -> None:
    grid = SplineGrid(n_theta, n_z, z_min, z_max)
    np.testing.assert_allclose(grid.knots_z(), clamped_knots(n_z, z_min, z_max), rtol=0,
                               atol=1e-12)
    np.testing.assert_allclose(grid.knots_theta(), periodic_knots(n_theta)[3:n_theta + 4],
                               rtol=0, atol=1e-12)
    assert (grid.m_theta, grid.m_z) == (n_theta, n_z + 3)


@pytest.mark.parametrize(("n_theta", "n_z", "z_min", "z_max"), GRIDS)
def test_evaluate_matches_scipy_on_independent_knots(n_theta, n_z, z_min, z_max) -> None:
    grid = SplineGrid(n_theta, n_z, z_min, z_max)
    rng = np.random.default_rng(n_theta * 10 + n_z)
    ctrl = rng.normal(size=(grid.m_theta, grid.m_z))
    span = z_max - z_min
    theta = np.concatenate([rng.uniform(-9.0, 15.0, 200), [0.0, TWO_PI, -1e-15, TWO_PI / n_theta]])
    z = np.concatenate([rng.uniform(z_min - 0.2 * span, z_max + 0.2 * span, 200),
                        [z_min, z_max, z_min + span / n_z, z_max]])
    got = evaluate_spline(grid, ctrl, theta, z)
    want = scipy_surface(n_theta, n_z, z_min, z_max, ctrl, theta, z)
    for g, w, name in zip(got, want, ("S", "dS/dtheta", "dS/dz"), strict=True):
        np.testing.assert_allclose(g, w, rtol=0, atol=1e-10 * max(1.0, np.abs(w).max()),
                                   err_msg=name)


def test_the_surface_of_several_regions_matches_scipy_region_by_region() -> None:
    """``BSplineSurface`` (each region's cells in power form) against scipy on each region's
    own independent knots, both sides of the region borders."""
    rng = np.random.default_rng(7)
    bounds = [0.0, 4.0, 5.1, 10.0]
    regions = []
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        grid = SplineGrid(8, 8, a, b)
        regions.append(BSplineRegion(grid, 6.0 + 0.1 * rng.normal(size=(grid.m_theta, grid.m_z)),
                                     100, 0.01))
    surf = BSplineSurface(regions)
    theta = rng.uniform(0.0, TWO_PI, 600)
    z = rng.uniform(0.0, 10.0, 600)
    got = surf.evaluate(theta, z)
    for k, (a, b) in enumerate(zip(bounds[:-1], bounds[1:], strict=True)):
        # a region owns [a, b) (the last one its top too)
        inside = (z >= a) & ((z < b) | (k == len(bounds) - 2))
        want = scipy_surface(8, 8, a, b, regions[k].ctrl, theta[inside], z[inside])
        for g, w in zip(got, want, strict=True):
            np.testing.assert_allclose(g[inside], w, rtol=0, atol=1e-9)


@pytest.mark.parametrize(("n_theta", "n_z", "z_min", "z_max"), GRIDS[1:3])
def test_normal_equations_match_a_scipy_design_matrix(n_theta, n_z, z_min, z_max) -> None:
    """The normal matrix and right-hand side of weighted least squares, against a design
    matrix whose columns are scipy basis splines on the independent knots."""
    grid = SplineGrid(n_theta, n_z, z_min, z_max)
    rng = np.random.default_rng(3)
    n = 400
    theta = rng.uniform(-1.0, 8.0, n)
    z = rng.uniform(z_min, z_max, n)
    y = rng.normal(size=n)
    w = rng.uniform(0.0, 1.0, n)
    design = np.empty((n, grid.n_control))
    for i in range(grid.m_theta):
        for k in range(grid.m_z):
            unit = np.zeros((grid.m_theta, grid.m_z))
            unit[i, k] = 1.0
            col = vector_from_control(grid, unit)
            design[:, int(np.flatnonzero(col)[0])] = scipy_surface(
                n_theta, n_z, z_min, z_max, unit, theta, z)[0]
    ne = normal_equations(grid, accumulate_moments(grid, theta, z, y, w))
    a_ref = design.T @ (w[:, None] * design)
    np.testing.assert_allclose(ne.dense(), a_ref, rtol=0, atol=1e-10 * np.abs(a_ref).max())
    np.testing.assert_allclose(ne.b, design.T @ (w * y), rtol=0, atol=1e-10)
