"""Region areas against areas computed another way: the frustum's formula, a polyline's length,
a triangulated mesh of the reference surface.

``pixel_area_m2`` and the regions built on it are summed over pixels from R and its slopes;
the oracles here never call it: they measure the surface as a set of points in space.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from furnace_wall.tasks.regions import RegionGrid, RegionRule, pixel_area_m2, regions_of_map

TWO_PI = 2.0 * math.pi


def mesh_area(radius, theta0: float, theta1: float, z0: float, z1: float, n: int) -> float:
    """Area (m^2) of the surface r = radius(theta, z) over a (theta, z) rectangle: the sum of
    the triangles of an n x n grid of its points in space (x, y, z)."""
    th, zz = np.meshgrid(np.linspace(theta0, theta1, n + 1), np.linspace(z0, z1, n + 1),
                         indexing="ij")
    r = radius(th, zz)
    p = np.stack([r * np.cos(th), r * np.sin(th), zz], axis=-1)
    a, b, c, d = p[:-1, :-1], p[1:, :-1], p[1:, 1:], p[:-1, 1:]
    t1 = np.linalg.norm(np.cross(b - a, c - a), axis=-1)
    t2 = np.linalg.norm(np.cross(c - a, d - a), axis=-1)
    return float(0.5 * (t1.sum() + t2.sum()))


def converged_mesh_area(radius, theta0: float, theta1: float, z0: float, z1: float) -> tuple[float, float]:
    """The mesh area extrapolated from n and 2n triangles a side (the error falls as 1/n^2),
    and a bound on its error (the size of the extrapolation step)."""
    a1 = mesh_area(radius, theta0, theta1, z0, z1, 600)
    a2 = mesh_area(radius, theta0, theta1, z0, z1, 1200)
    best = a2 + (a2 - a1) / 3.0
    return best, abs(a2 - a1) / 3.0


def wavy(theta, z):
    """The paper-like distorted cone: R = 3 + 0.3 (z - 1) + 0.2 sin 2 theta sin(2 pi z / 6.6)."""
    return 3.0 + 0.3 * (z - 1.0) + 0.2 * np.sin(2.0 * theta) * np.sin(TWO_PI * z / 6.6)


def wavy_evaluate(theta, z):
    theta = np.asarray(theta, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    k = TWO_PI / 6.6
    r = wavy(theta, z)
    d_theta = 0.4 * np.cos(2.0 * theta) * np.sin(k * z)
    d_z = 0.3 + 0.2 * np.sin(2.0 * theta) * k * np.cos(k * z)
    return r, d_theta, d_z


def cone_evaluate(r0: float, slope: float, z0: float):
    def evaluate(theta, z):
        z = np.asarray(z, dtype=np.float64)
        return r0 + slope * (z - z0), np.zeros_like(z), np.full_like(z, slope)
    return evaluate


def pixel_centres(n_theta: int, n_z: int, z0: float, z1: float) -> tuple[np.ndarray, np.ndarray]:
    th = (np.arange(n_theta) + 0.5) * (TWO_PI / n_theta)
    zz = z0 + (np.arange(n_z) + 0.5) * ((z1 - z0) / n_z)
    return np.meshgrid(th, zz, indexing="ij")


def test_cone_pixels_add_up_to_the_frustum() -> None:
    """R linear in z: the pixel areas sum to pi (R0 + R1) * slant height exactly."""
    r0, slope, z0, z1 = 5.8, 0.55, 4.0, 5.1
    n_theta, n_z = 720, 110
    th, zz = pixel_centres(n_theta, n_z, z0, z1)
    r, rt, rz = cone_evaluate(r0, slope, z0)(th, zz)
    got = pixel_area_m2(r, rt, rz, TWO_PI / n_theta, (z1 - z0) / n_z).sum()
    r1 = r0 + slope * (z1 - z0)
    want = math.pi * (r0 + r1) * math.hypot(z1 - z0, r1 - r0)
    assert got == pytest.approx(want, rel=1e-12)


def test_a_non_circular_cylinder_is_its_perimeter_times_its_height() -> None:
    """R varies round the wall only: the area is the height times the length of the section,
    measured as a polyline of a million points in (x, y)."""
    height = 2.5
    n_theta, n_z = 2000, 5
    th, zz = pixel_centres(n_theta, n_z, 0.0, height)
    r = 3.0 + 0.4 * np.cos(2.0 * th)
    rt = -0.8 * np.sin(2.0 * th)
    got = pixel_area_m2(r, rt, np.zeros_like(r), TWO_PI / n_theta, height / n_z).sum()
    t = np.linspace(0.0, TWO_PI, 1_000_001)
    rr = 3.0 + 0.4 * np.cos(2.0 * t)
    perimeter = np.hypot(np.diff(rr * np.cos(t)), np.diff(rr * np.sin(t))).sum()
    # the polyline's chords fall short of the curve by ~ L h^2 / 24 (h ~ 2e-5 m): 1e-10 relative
    assert got == pytest.approx(perimeter * height, rel=1e-9)


def test_pixels_of_a_distorted_cone_add_up_to_its_mesh_area() -> None:
    """R with both slopes: the pixel areas over the whole wall match a triangulated mesh."""
    z0, z1 = 1.0, 4.3
    n_theta, n_z = 1500, 900
    th, zz = pixel_centres(n_theta, n_z, z0, z1)
    got = pixel_area_m2(*wavy_evaluate(th, zz), TWO_PI / n_theta, (z1 - z0) / n_z).sum()
    want, err = converged_mesh_area(wavy, 0.0, TWO_PI, z0, z1)
    # the pixel sum is a midpoint rule (error ~ h^2 / 24 times the second derivatives, under
    # 1e-6 relative here); dropping either slope term changes the sum by 0.5 % or more
    assert abs(got - want) <= 1e-6 * want + 2 * err


@pytest.mark.parametrize(("name", "surface", "evaluate"), [
    ("cone", lambda th, z: 4.0 + 0.5 * (z - 2.0), cone_evaluate(4.0, 0.5, 2.0)),
    ("distorted", wavy, wavy_evaluate),
])
def test_region_area_is_the_area_of_its_patch_on_the_surface(name, surface, evaluate) -> None:
    """A rectangular wearing patch on a fully observed map: its region's area is the mesh area
    of the same (theta, z) rectangle on the reference surface."""
    n_theta, n_z = 720, 300
    z_min, pixel_z = 1.0, 0.01
    grid = RegionGrid(n_z, n_theta, z_min, pixel_z, TWO_PI / n_theta)
    rng = np.random.default_rng(5)
    d = rng.normal(0.0, 0.003, (n_z, n_theta)).astype(np.float32)
    rows, cols = slice(40, 190), slice(100, 260)   # z 1.4 .. 2.9 m, theta 50 .. 130 degrees
    d[rows, cols] = 0.08
    (reg,) = regions_of_map(d, grid, RegionRule(0.05, 1, 0.01), evaluate, kinds=("wearing",))
    theta0, theta1 = cols.start * grid.pixel_theta_rad, cols.stop * grid.pixel_theta_rad
    za, zb = z_min + rows.start * pixel_z, z_min + rows.stop * pixel_z
    want, err = converged_mesh_area(surface, theta0, theta1, za, zb)
    assert reg["n_pixels"] == 150 * 160
    # the region sums pixel areas at 150 x 160 centres: a midpoint rule, ~1e-6 relative here
    assert abs(reg["area_m2"] - want) <= 1e-6 * want + 2 * err
    assert reg["volume_m3"] == pytest.approx(0.08 * reg["area_m2"], rel=1e-6)
