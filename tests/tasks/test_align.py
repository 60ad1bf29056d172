"""Tests of the alignment of one campaign to another (furnace_wall.tasks.align)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import pytest

from furnace_wall.tasks.align import (
    apply,
    axis_transform,
    robust_align,
    rotation_vector_matrix,
    transform_error,
    tukey_weights,
)
from furnace_wall.tasks.frame import AxisFrame
from furnace_wall.tasks.surfaces.base import ReferenceSurface


class WavyCone(ReferenceSurface):
    """R = 5 + 0.05 (z - 5) + A sin(3 theta + 0.4) sin(2 pi z / 7): a cone with an as-built
    waviness, analytic derivatives (a known surface to align to)."""

    method = "wavy"

    def __init__(self, amplitude_m: float = 0.02) -> None:
        self.a = amplitude_m

    @classmethod
    def fit(cls, *args: Any, **params: Any) -> WavyCone:  # pragma: no cover - not fitted
        raise NotImplementedError

    def evaluate(self, theta_rad, z_m):  # noqa: ANN001, ANN201
        th, z = np.broadcast_arrays(np.asarray(theta_rad, float), np.asarray(z_m, float))
        k = 2 * np.pi / 7
        r = 5 + 0.05 * (z - 5) + self.a * np.sin(3 * th + 0.4) * np.sin(k * z)
        r_th = 3 * self.a * np.cos(3 * th + 0.4) * np.sin(k * z)
        r_z = 0.05 + self.a * k * np.sin(3 * th + 0.4) * np.cos(k * z)
        return r, r_th, r_z

    def to_params(self) -> dict[str, Any]:  # pragma: no cover
        return {"a": self.a}

    @classmethod
    def from_params(cls, params: Mapping[str, Any]) -> WavyCone:  # pragma: no cover
        return cls(params["a"])


FRAME = AxisFrame.from_arrays(np.array([500010.0, 200003.0, 100.0]),
                              np.array([0.003, -0.002, 1.0]))


def wall_points(surface: ReferenceSurface, n: int, rng: np.random.Generator,
                noise_m: float = 0.003) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World points on the surface about FRAME (plus normal noise) and their map coordinates."""
    theta = rng.uniform(0, 2 * np.pi, n)
    z0 = FRAME.point[2] / FRAME.direction[2]
    z = z0 + rng.uniform(0.5, 9.5, n)
    r = surface.evaluate(theta, z)[0]
    r = r + noise_m * rng.standard_normal(n)
    e1, e2, d = FRAME.basis()
    p = np.asarray(FRAME.point)
    origin = p - (p[2] / d[2]) * d
    xyz = origin + np.outer(r * np.cos(theta), e1) + np.outer(r * np.sin(theta), e2) + np.outer(z, d)
    return xyz, theta, z


def survey_error(turn_deg: float, tilt_deg: float, shift_m: np.ndarray) -> np.ndarray:
    """A rigid error about the furnace bottom, world' = R world + t."""
    rot = rotation_vector_matrix(np.radians([tilt_deg, -tilt_deg / 2, turn_deg]))
    centre = np.asarray(FRAME.point)
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = centre + shift_m - rot @ centre
    return out


def test_axis_transform_keeps_map_coordinates():
    current = AxisFrame.from_arrays(np.array([3.0, -2.0, 10.0]), np.array([0.01, 0.02, 1.0]))
    rng = np.random.default_rng(1)
    xyz = rng.normal(size=(50, 3)) * 4 + np.array([3.0, -2.0, 15.0])
    t = axis_transform(current, FRAME)
    got = FRAME.to_cylindrical(apply(t, xyz))
    want = current.to_cylindrical(xyz)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(g, w, atol=1e-9)
    np.testing.assert_allclose(t[:3, :3] @ t[:3, :3].T, np.eye(3), atol=1e-12)


def test_tukey_weights_zero_past_c_sigma():
    w = tukey_weights(np.array([0.0, 0.5, 1.0, 2.0]), 1.0 / 4.685)
    np.testing.assert_allclose(w, [1.0, 0.75**2, 0.0, 0.0])


@pytest.mark.parametrize("changed", [False, True])
def test_robust_align_recovers_a_survey_error(changed):
    """The current campaign is the baseline's wall seen through a survey error of 0.05 degrees
    and centimetres; with changed wall (a fifth of the points 2-8 cm off) Tukey's weights keep
    it from pulling. With 0.1 mm noise (so the waviness alone decides the turn) the transform
    found is the inverse of the error within 0.5 mm over the wall and its turn within 4 of the
    standard errors the alignment reports."""
    rng = np.random.default_rng(7)
    surface = WavyCone()
    xyz, theta, z = wall_points(surface, 60_000, rng, noise_m=1e-4)
    if changed:
        moved = (np.mod(theta, 2 * np.pi) < 1.2) & (z - z.min() > 4.0)
        e1, e2, d = FRAME.basis()
        radial = np.outer(np.cos(theta), e1) + np.outer(np.sin(theta), e2)
        depth = rng.uniform(0.02, 0.08, moved.sum()) * rng.choice([-1, 1], moved.sum())
        xyz[moved] += radial[moved] * depth[:, None]
    error = survey_error(0.05, 0.01, np.array([0.03, -0.02, 0.025]))
    current = apply(error, xyz)
    result = robust_align(current, surface, FRAME, (z.min(), z.max()))
    truth = np.linalg.inv(error)
    dist_m, angle_deg = transform_error(result.transform, truth, xyz[::100])
    assert dist_m < 5e-4
    assert angle_deg < 4 * np.degrees(np.sqrt(result.covariance[2, 2]))
    assert result.sigma_m == pytest.approx(1e-4, rel=0.15)


def test_robust_align_without_waviness_cannot_see_the_turn():
    """On a perfect cone the turn about the axis is not observable: the alignment must not
    invent one (its standard error says so), while the shift and tilt are still found."""
    rng = np.random.default_rng(3)
    surface = WavyCone(amplitude_m=0.0)
    xyz, _theta, z = wall_points(surface, 60_000, rng)
    error = survey_error(0.0, 0.01, np.array([0.02, 0.01, 0.0]))
    result = robust_align(apply(error, xyz), surface, FRAME, (z.min(), z.max()))
    dist_m, _ = transform_error(result.transform, np.linalg.inv(error), xyz[::100])
    assert dist_m < 1e-3
    assert np.degrees(np.sqrt(result.covariance[2, 2])) > 1.0


def test_robust_align_turn_within_its_standard_error():
    """With 3 mm noise the waviness alone fixes the turn only to its standard error (the
    alignment says how well): the error found is within 4 of them."""
    rng = np.random.default_rng(11)
    surface = WavyCone()
    xyz, _theta, z = wall_points(surface, 60_000, rng)
    error = survey_error(0.05, 0.01, np.array([0.03, -0.02, 0.025]))
    result = robust_align(apply(error, xyz), surface, FRAME, (z.min(), z.max()))
    rel = result.transform[:3, :3] @ error[:3, :3]
    turn = 0.5 * (rel[1, 0] - rel[0, 1])
    assert abs(turn) < 4 * np.sqrt(result.covariance[2, 2])
    assert np.sqrt(result.covariance[2, 2]) > 1e-5       # and it says the turn is weak


def test_measured_surface_pins_the_turn():
    """Aligned to the reference plus the baseline's measured relief (unchanged patches), the
    turn is found within 0.002 degrees and the wall within 1 mm, changed cells left out."""
    from furnace_wall.tasks.align import MeasuredSurface
    from furnace_wall.tasks.change import ChangeGrid, cell_moments, mean_var

    rng = np.random.default_rng(5)
    surface = WavyCone()
    z0 = FRAME.point[2] / FRAME.direction[2]
    grid = ChangeGrid.plan(z0, z0 + 10.0, 5.0, 0.1)

    def relief(theta, z):  # bumps 3 cm high, 0.3 rad and 0.6 m across, a grid of them
        return 0.03 * (np.sin(10 * theta) * np.sin(2 * np.pi * (z - z0) / 1.2)) ** 2

    def epoch(n, changed):
        xyz, theta, z = wall_points(surface, n, rng)
        dz = relief(theta, z) + (0.04 * ((z - z0 > 6) & (theta < 1.0)) if changed else 0.0)
        e1, e2, _ = FRAME.basis()
        radial = np.outer(np.cos(theta), e1) + np.outer(np.sin(theta), e2)
        return xyz + radial * dz[:, None]

    base = epoch(400_000, False)
    th, zz, rr = FRAME.to_cylindrical(base)
    mom = cell_moments(grid.cell_index(th, zz), surface.difference(th, zz, rr), grid.n_cells, 0.3)
    mean, _var, _n = mean_var(mom)
    measured = MeasuredSurface(surface, mean.reshape(grid.n_z, grid.n_theta), grid.z_min_m,
                               grid.cell_z_m, grid.cell_theta_rad)
    cur = epoch(100_000, True)
    error = survey_error(0.05, 0.01, np.array([0.03, -0.02, 0.025]))
    moved = apply(error, cur)
    first = robust_align(moved, surface, FRAME, (z0 + 0.5, z0 + 9.5))
    second = robust_align(apply(first.transform, moved), measured, FRAME, (z0 + 0.5, z0 + 9.5))
    found = second.transform @ first.transform
    dist_m, angle_deg = transform_error(found, np.linalg.inv(error), cur[::100])
    assert angle_deg < 2e-3
    assert dist_m < 1e-3
