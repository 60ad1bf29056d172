"""Alignment of one campaign to another's frame: from the two axes, then point-to-surface.

Two campaigns of one furnace are registered by different surveys, off by centimetres and
hundredths of a degree. The two fitted axes give the tilt and the offset (``axis_transform``
maps the current map frame onto the baseline's), but not the turn about the axis or the shift
along it. Those come from the as-built distortion, which does not change between campaigns and
which the baseline's reference surface follows: ``robust_align`` moves the current epoch's
points, rigidly and in all six degrees of freedom, onto the baseline's reference surface by
Gauss-Newton on the point-to-surface distance (the distance along the surface normal,
linearised as point-to-plane). Tukey's biweight (c = 4.685 robust sigmas) gives changed wall
(patches that grew, new and repaired ones) and inner structures no weight, so they do not pull.

The distortion alone pins the turn only weakly: a turn of alpha moves the wall along its normal
by R_theta alpha, and R_theta of a few-centimetre distortion is ~0.05 m/rad, so 0.005 degrees is
4 um, under 3 mm of noise per point. The wall's own relief does much better: patches that did
not change have slopes of tens of centimetres per metre. ``MeasuredSurface`` is the baseline's
reference plus the baseline's measured mean distance per change cell; aligning to it after the
reference (``robust_align`` twice) uses every unchanged feature, while Tukey's weights leave out
the cells that changed.

Transforms are (4, 4) matrices in column form, x_b = R x_c + t, world metres.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from furnace_wall.tasks.change import ChangeGrid
from furnace_wall.tasks.frame import AxisFrame
from furnace_wall.tasks.surfaces.base import ReferenceSurface

TUKEY_C = 4.685
#: points farther than this from the reference at the start are not wall (pipes, platform)
GATE_M = 0.15
MAX_ITERATIONS = 30
#: stop when the last step moved no point of a 10 m lever by more than this
STEP_TOL_M = 1e-6


def _frame_origin_basis(frame: AxisFrame) -> tuple[np.ndarray, np.ndarray]:
    """The world point of map coordinates (z = 0 on the axis) and the basis [e1 e2 d] as
    columns: q = origin + B (r cos theta, r sin theta, z)."""
    e1, e2, d = frame.basis()
    p = np.asarray(frame.point, dtype=np.float64)
    return p - (p[2] / d[2]) * d, np.column_stack([e1, e2, d])


def axis_transform(current: AxisFrame, baseline: AxisFrame) -> np.ndarray:
    """The rigid transform that gives every current world point its current map coordinates in
    the baseline's frame (tilt and offset from the axes; turn and height as the frames say).

    Parameters
    ----------
    current, baseline : AxisFrame
        The two campaigns' fitted axes, each in its own world coordinates (metres).

    Returns
    -------
    numpy.ndarray
        (4, 4) x_b = R x_c + t.
    """
    oc, bc = _frame_origin_basis(current)
    ob, bb = _frame_origin_basis(baseline)
    rot = bb @ bc.T
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = ob - rot @ oc
    return out


def apply(transform: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """(n, 3) world points moved by a (4, 4) transform."""
    return np.asarray(xyz, dtype=np.float64) @ transform[:3, :3].T + transform[:3, 3]


def rotation_vector_matrix(omega: np.ndarray) -> np.ndarray:
    """The rotation by the vector ``omega`` (radians, Rodrigues)."""
    angle = float(np.linalg.norm(omega))
    if angle == 0.0:
        return np.eye(3)
    k = omega / angle
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(angle) * kx + (1.0 - np.cos(angle)) * (kx @ kx)


def surface_normals(surface: ReferenceSurface, frame: AxisFrame, theta_rad: np.ndarray,
                    z_m: np.ndarray) -> np.ndarray:
    """(n, 3) unit world normals of the reference at map points, pointing away from the axis:
    in (r, theta, z) the normal of r = R(theta, z) is along (1, -R_theta / R, -R_z)."""
    radius, d_theta, d_z = surface.evaluate(theta_rad, z_m)
    e1, e2, d = frame.basis()
    c, s = np.cos(theta_rad), np.sin(theta_rad)
    er = c[:, None] * e1 + s[:, None] * e2
    et = -s[:, None] * e1 + c[:, None] * e2
    n = er - (d_theta / radius)[:, None] * et - d_z[:, None] * d
    return n / np.linalg.norm(n, axis=1)[:, None]


class MeasuredSurface(ReferenceSurface):
    """A reference surface plus a measured offset along its normal on a grid of cells (the
    baseline's mean distance per cell), bilinear between cell centres (periodic in theta);
    NaN where a corner cell is unobserved.

    Parameters
    ----------
    reference : ReferenceSurface
        The fitted reference.
    offset_m : numpy.ndarray
        (n_z, n_theta) mean distance along the normal per cell (metres), NaN = unobserved.
    z_min_m, cell_z_m, cell_theta_rad : float
        The grid: row i's centre at z_min + (i + 0.5) cell_z, column j's at (j + 0.5) cell_theta.
    """

    method = "measured"

    def __init__(self, reference: ReferenceSurface, offset_m: np.ndarray, z_min_m: float,
                 cell_z_m: float, cell_theta_rad: float) -> None:
        self.reference = reference
        self.offset = np.asarray(offset_m, dtype=np.float64)
        self.z_min_m, self.cell_z_m, self.cell_theta_rad = z_min_m, cell_z_m, cell_theta_rad

    @classmethod
    def fit(cls, *args: Any, **params: Any) -> MeasuredSurface:  # pragma: no cover
        raise NotImplementedError("a measured surface is built from cells, not fitted")

    def to_params(self) -> dict[str, Any]:  # pragma: no cover - lives in one process
        raise NotImplementedError("a measured surface is not stored")

    @classmethod
    def from_params(cls, params: Mapping[str, Any]) -> MeasuredSurface:  # pragma: no cover
        raise NotImplementedError("a measured surface is not stored")

    def _offset(self, theta: np.ndarray, z: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n_z, n_t = self.offset.shape
        u = np.mod(theta, 2 * np.pi) / self.cell_theta_rad - 0.5
        v = (z - self.z_min_m) / self.cell_z_m - 0.5
        j0 = np.floor(u)
        i0 = np.floor(v)
        fu, fv = u - j0, v - i0
        inside = (i0 >= 0) & (i0 < n_z - 1)
        i0 = np.where(inside, i0, 0).astype(np.int64)
        j0 = np.mod(j0, n_t).astype(np.int64)
        j1 = np.mod(j0 + 1, n_t)
        d00, d01 = self.offset[i0, j0], self.offset[i0, j1]
        d10, d11 = self.offset[i0 + 1, j0], self.offset[i0 + 1, j1]
        val = (1 - fv) * ((1 - fu) * d00 + fu * d01) + fv * ((1 - fu) * d10 + fu * d11)
        d_t = ((1 - fv) * (d01 - d00) + fv * (d11 - d10)) / self.cell_theta_rad
        d_z = ((1 - fu) * (d10 - d00) + fu * (d11 - d01)) / self.cell_z_m
        nan = np.where(inside, 0.0, np.nan)
        return val + nan, d_t + nan, d_z + nan

    def evaluate(self, theta_rad: np.ndarray, z_m: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """R + offset (radial: the normal offset times the normal's secant), and its
        derivatives (the secant's own change neglected: it varies slowly)."""
        theta, z = np.broadcast_arrays(np.asarray(theta_rad, np.float64),
                                       np.asarray(z_m, np.float64))
        radius, r_t, r_z = self.reference.evaluate(theta, z)
        scale = np.sqrt(1.0 + (r_t / radius) ** 2 + r_z**2)
        val, d_t, d_z = self._offset(theta, z)
        return radius + scale * val, r_t + scale * d_t, r_z + scale * d_z


def tukey_weights(residual: np.ndarray, sigma: float, c: float = TUKEY_C) -> np.ndarray:
    """Tukey's biweight (1 - u^2)^2 for |u| < 1, u = residual / (c sigma); 0 beyond."""
    u = residual / (c * sigma)
    return np.where(np.abs(u) < 1.0, (1.0 - u * u) ** 2, 0.0)


def robust_sigma(residual: np.ndarray) -> float:
    """1.4826 times the median absolute deviation from the median (metres)."""
    med = np.median(residual)
    return float(1.4826 * np.median(np.abs(residual - med)))


@dataclass(frozen=True, slots=True)
class Alignment:
    """The result of ``robust_align``: the transform found (applied after the points' own),
    its covariance (6 x 6 over rotation vector, radians, and translation, metres, about
    ``centre``), the robust residual and how many points carried weight."""

    transform: np.ndarray
    covariance: np.ndarray
    centre: np.ndarray
    sigma_m: float
    rms_m: float
    n_points: int
    n_weighted: int
    iterations: int

    def normal_sigma(self, xyz: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """Standard error (metres) along ``normals`` of where the transform puts world points
        ``xyz``: sqrt(J C J^T) with J = [(x - centre) x n, n]."""
        jac = np.hstack([np.cross(xyz - self.centre, normals), normals])
        return np.sqrt(np.einsum("ij,jk,ik->i", jac, self.covariance, jac))


def robust_align(xyz: np.ndarray, surface: ReferenceSurface, frame: AxisFrame,
                 z_range_m: tuple[float, float], *, gate_m: float = GATE_M,
                 max_iterations: int = MAX_ITERATIONS, free_turn: bool = True) -> Alignment:
    """Move world points rigidly onto a reference surface, Tukey-weighted point-to-plane
    Gauss-Newton in six degrees of freedom.

    Parameters
    ----------
    xyz : numpy.ndarray
        (n, 3) float64 world points (metres) of one campaign, already in the reference's world
        (e.g. moved by ``axis_transform``).
    surface : ReferenceSurface
        The reference (the baseline's) in the map frame of ``frame``.
    frame : AxisFrame
        The reference's axis.
    z_range_m : (float, float)
        The wall's map heights (metres); points outside are not used.
    gate_m : float
        Points farther than this from the reference at the start are left out (metres).
    max_iterations : int
        Gauss-Newton steps at most.
    free_turn : bool
        Whether the turn about the axis is fitted; False keeps it (a reference whose
        distortion is too weak to fix the turn would let it wander).

    Returns
    -------
    Alignment
        The increment transform (x' = R x + t), its covariance and residuals.

    Raises
    ------
    ValueError
        When fewer than 100 points lie on the wall.
    """
    pts = np.asarray(xyz, dtype=np.float64)
    theta, z, r = frame.to_cylindrical(pts)
    diff = surface.difference(theta, z, r)
    keep = (np.isfinite(diff) & (np.abs(diff) < gate_m) & (z >= z_range_m[0])
            & (z <= z_range_m[1]))
    pts = pts[keep]
    if pts.shape[0] < 100:
        raise ValueError(f"only {pts.shape[0]} points lie within {gate_m} m of the reference")
    # rotations about a point of the axis: on a wall with no relief about the axis the turn
    # then has no gradient at all (q - centre and the normal span a plane through the axis)
    e1, e2, d = frame.basis()
    p = np.asarray(frame.point, dtype=np.float64)
    centre = p + float((pts.mean(axis=0) - p) @ d) * d
    basis = np.column_stack([e1, e2, d])
    total = np.eye(4)
    q = pts.copy()
    iterations = 0
    sigma = max(robust_sigma(diff[keep]), 1e-5)
    for iterations in range(1, max_iterations + 1):  # noqa: B007 - reported
        e, w, jac = _linearise(q, surface, frame, centre, sigma, free_turn)
        # the next weights from these residuals: the first ones are loose (the start is off)
        sigma = max(robust_sigma(e[w > 0]) if np.any(w > 0) else sigma, 1e-5)
        step = np.linalg.solve(_normal(jac, w), -((jac * w[:, None]).T @ e))
        step[:3] = basis @ step[:3]          # the rotation was solved for along (e1, e2, d)
        inc = np.eye(4)
        inc[:3, :3] = rotation_vector_matrix(step[:3])
        inc[:3, 3] = centre + step[3:] - inc[:3, :3] @ centre
        q = apply(inc, q)
        total = inc @ total
        if np.linalg.norm(step[:3]) * 10.0 + np.linalg.norm(step[3:]) < STEP_TOL_M:
            break
    e, w, jac = _linearise(q, surface, frame, centre, sigma, free_turn)
    dof = max(float(w.sum()) - 6.0, 1.0)
    var = float(np.sum(w * e * e) / dof)
    rot = np.zeros((6, 6))
    rot[:3, :3] = basis
    rot[3:, 3:] = np.eye(3)
    cov = var * (rot @ np.linalg.inv(_normal(jac, w)) @ rot.T)
    sel = w > 0
    return Alignment(total, cov, centre, float(sigma), float(np.sqrt(np.mean(e[sel] ** 2))),
                     int(pts.shape[0]), int(np.count_nonzero(sel)), iterations)


def stable_points(q: np.ndarray, surface: ReferenceSurface, frame: AxisFrame, grid: ChangeGrid,
                  sigma_m: float, z_score: float = 3.0, point_cut: float = 3.0) -> np.ndarray:
    """Which points lie in cells that did not change: the mean residual of a cell's points
    within ``z_score`` of its standard error sigma / sqrt(n), and the point's own residual
    within ``point_cut`` sigmas. Changes of a few millimetres hide inside Tukey's band point by
    point but not in a cell's mean, and would pull the turn; a cut at 3 sigmas rather than
    Tukey's 4.685 left 0.0013 instead of 0.0077 degrees of turn on the simulated pair."""
    theta, z, r = frame.to_cylindrical(q)
    e = surface.difference(theta, z, r)
    cell = grid.cell_index(theta, z)
    ok = (cell >= 0) & np.isfinite(e) & (np.abs(e) < point_cut * sigma_m)
    n = np.bincount(cell[ok], minlength=grid.n_cells).astype(np.float64)
    total = np.bincount(cell[ok], weights=e[ok], minlength=grid.n_cells)
    with np.errstate(invalid="ignore", divide="ignore"):
        score = np.abs(total / n) * np.sqrt(n) / sigma_m
    still = np.where(n > 0, score <= z_score, False)
    return ok & still[np.where(cell >= 0, cell, 0)]


def _normal(jac: np.ndarray, w: np.ndarray) -> np.ndarray:
    """J^T W J, damped by 1e-12 of its trace: a wall with no relief about its axis leaves the
    turn unobservable; the damping keeps it at zero with a huge variance that says so."""
    normal = (jac * w[:, None]).T @ jac
    return normal + np.eye(6) * (1e-12 * np.trace(normal))


def _linearise(q: np.ndarray, surface: ReferenceSurface, frame: AxisFrame, centre: np.ndarray,
               sigma: float, free_turn: bool = True
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Residuals, Tukey weights (0 where the surface is undefined) and the point-to-plane
    Jacobian [(q - centre) x n, n] of the points ``q``, its rotation part along the frame's
    (e1, e2, d) (the d column zero when the turn is held)."""
    theta, z, r = frame.to_cylindrical(q)
    e = surface.difference(theta, z, r)
    normals = surface_normals(surface, frame, theta, z)
    ok = np.isfinite(e) & np.all(np.isfinite(normals), axis=1)
    e = np.where(ok, e, 0.0)
    normals = np.where(ok[:, None], normals, 0.0)
    w = tukey_weights(e, sigma) * ok
    rot = np.cross(q - centre, normals) @ np.column_stack(frame.basis())
    if not free_turn:
        rot[:, 2] = 0.0
    return e, w, np.hstack([rot, normals])


def transform_error(estimate: np.ndarray, truth: np.ndarray, at: np.ndarray
                    ) -> tuple[float, float]:
    """How far two transforms are apart: the largest displacement (metres) of the points
    ``at`` (n, 3) between them, and the angle of the relative rotation (degrees)."""
    rel = estimate[:3, :3] @ truth[:3, :3].T
    # the skew part keeps its precision at small angles, where arccos of the trace does not
    skew = np.array([rel[2, 1] - rel[1, 2], rel[0, 2] - rel[2, 0], rel[1, 0] - rel[0, 1]])
    angle = float(np.degrees(np.arcsin(min(np.linalg.norm(skew) / 2.0, 1.0))))
    moved = np.linalg.norm(apply(estimate, at) - apply(truth, at), axis=1)
    return float(np.max(moved)), angle
