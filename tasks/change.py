"""Change between two campaigns on a grid of cells, with a level of detection (as M3C2).

Both campaigns' points are measured against the *same* reference (the baseline's), along its
normal, in the baseline's map frame. Each cell of the change grid (a few centimetres, so it
holds enough points of either campaign for a mean and a spread) keeps, per campaign, the count,
sum and sum of squares of those distances (``cell_moments``: partial sums that add up over point
chunks). From them ``change_from_moments`` gives

- change = mean_current - mean_baseline (metres, + = the wall moved away from the axis, wearing);
- lod = q sqrt(s_b^2 / n_b + s_c^2 / n_c) + registration (M3C2's level of detection at 95 %,
  Lague et al. 2013, with the registration's uncertainty added as a distance along the normal),
  q = 1.96 (M3C2's normal quantile) or, by default, the 97.5 % quantile of Student's t for the
  cell's Welch-Satterthwaite degrees of freedom: a cell holds ~10 points of a campaign, where
  1.96 with sample variances lets ~1.4 % of unchanged cells through (measured on the simulated
  campaigns) instead of the 5 % tail it means, and q tends to 1.96 as the cell fills;
- significant = |change| > lod.

A cell with fewer than ``min_points`` points of either campaign has no change (NaN).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: z = 1.96: the two-sided 95 % level
LOD_Z = 1.96
MIN_POINTS = 4
#: sums per cell: count, sum, sum of squares
MOMENTS = 3


@dataclass(frozen=True, slots=True)
class ChangeGrid:
    """Cells on the unrolled (theta, z) plane of the baseline's frame: row i covers
    z_min_m + [i, i + 1) cell_z_m, column j theta in [j, j + 1) cell_theta_rad."""

    z_min_m: float
    n_z: int
    n_theta: int
    cell_z_m: float
    cell_theta_rad: float

    @classmethod
    def plan(cls, z_min_m: float, z_max_m: float, mean_radius_m: float,
             cell_m: float) -> ChangeGrid:
        """Square cells of about ``cell_m`` metres at the mean radius (whole columns round)."""
        if not cell_m > 0:
            raise ValueError(f"cell size {cell_m!r} m is not positive")
        n_theta = max(8, int(round(2 * math.pi * mean_radius_m / cell_m)))
        n_z = max(1, int(math.ceil((z_max_m - z_min_m) / cell_m)))
        return cls(float(z_min_m), n_z, n_theta, float(cell_m), 2 * math.pi / n_theta)

    @property
    def n_cells(self) -> int:
        return self.n_z * self.n_theta

    def cell_index(self, theta_rad: np.ndarray, z_m: np.ndarray) -> np.ndarray:
        """Flat cell index (row-major, (z, theta)) of each point, -1 outside the grid."""
        row = np.floor((np.asarray(z_m) - self.z_min_m) / self.cell_z_m)
        col = np.floor(np.mod(theta_rad, 2 * math.pi) / self.cell_theta_rad)
        col = np.minimum(col, self.n_theta - 1)
        ok = (row >= 0) & (row < self.n_z) & np.isfinite(row) & np.isfinite(col)
        return np.where(ok, row * self.n_theta + col, -1).astype(np.int64)

    def z_centers(self) -> np.ndarray:
        return self.z_min_m + (np.arange(self.n_z) + 0.5) * self.cell_z_m

    def theta_centers(self) -> np.ndarray:
        return (np.arange(self.n_theta) + 0.5) * self.cell_theta_rad

    def to_dict(self) -> dict[str, float | int]:
        return {"z_min_m": self.z_min_m, "n_z": self.n_z, "n_theta": self.n_theta,
                "cell_z_m": self.cell_z_m, "cell_theta_rad": self.cell_theta_rad}


def cell_moments(cell: np.ndarray, distance_m: np.ndarray, n_cells: int,
                 gate_m: float) -> np.ndarray:
    """(3, n_cells) float64: count, sum and sum of squares of the distances per cell, of the
    points inside the grid (``cell`` >= 0) and within ``gate_m`` of the reference (the rest is
    not this wall: pipes, platform, floor)."""
    d = np.asarray(distance_m, dtype=np.float64)
    ok = (cell >= 0) & np.isfinite(d) & (np.abs(d) < gate_m)
    c, v = cell[ok], d[ok]
    out = np.empty((MOMENTS, n_cells))
    out[0] = np.bincount(c, minlength=n_cells)
    out[1] = np.bincount(c, weights=v, minlength=n_cells)
    out[2] = np.bincount(c, weights=v * v, minlength=n_cells)
    return out


def mean_var(moments: np.ndarray, min_points: int = MIN_POINTS
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per cell mean, sample variance (ddof 1) and count; NaN below ``min_points``."""
    n = moments[0]
    enough = n >= max(min_points, 2)
    safe = np.where(enough, n, 1.0)
    mean = moments[1] / safe
    var = np.maximum(moments[2] / safe - mean * mean, 0.0) * safe / np.maximum(safe - 1.0, 1.0)
    return np.where(enough, mean, np.nan), np.where(enough, var, np.nan), n


def change_from_moments(baseline: np.ndarray, current: np.ndarray, registration_m: np.ndarray
                        | float, *, min_points: int = MIN_POINTS, student: bool = True
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Change, level of detection and significance per cell.

    Parameters
    ----------
    baseline, current : numpy.ndarray
        (3, n_cells) moments of either campaign's distances to the same reference (metres).
    registration_m : float or numpy.ndarray
        The registration's uncertainty along the normal, per cell or one value (metres).
    min_points : int
        Fewest points of each campaign a cell needs.
    student : bool
        Student's t quantile for the cell's Welch degrees of freedom (else 1.96).

    Returns
    -------
    change_m, lod_m : numpy.ndarray
        float64 (n_cells,), NaN where a campaign has too few points.
    significant : numpy.ndarray
        bool (n_cells,), |change| > lod (False where NaN).
    """
    mb, vb, nb = mean_var(baseline, min_points)
    mc, vc, nc = mean_var(current, min_points)
    change = mc - mb
    with np.errstate(invalid="ignore", divide="ignore"):
        ub, uc = vb / nb, vc / nc
        q = LOD_Z
        if student:
            from scipy.stats import t as student_t

            dof = (ub + uc) ** 2 / (ub**2 / (nb - 1) + uc**2 / (nc - 1))
            q = np.where(np.isfinite(dof) & (dof > 0),
                         student_t.ppf(0.975, np.where(dof > 0, dof, 1.0)), LOD_Z)
        lod = q * np.sqrt(ub + uc) + registration_m
    lod = np.where(np.isfinite(change), lod, np.nan)
    significant = np.abs(np.nan_to_num(change)) > np.nan_to_num(lod, nan=np.inf)
    return change, lod, significant


def excess_spread(baseline: np.ndarray, current: np.ndarray,
                  min_points: int = MIN_POINTS) -> float:
    """The change's spread over the wall past what the points' noise explains (metres):
    sqrt(max(0, (1.4826 MAD of the change)^2 - median(s_b^2 / n_b + s_c^2 / n_c))).

    What is left is what the two campaigns do not share although the wall did not move: the
    registration's error as it shows on the wall, and each reference cell's own misfit. The
    median and MAD keep the changed cells (a few per cent) from counting."""
    mb, vb, nb = mean_var(baseline, min_points)
    mc, vc, nc = mean_var(current, min_points)
    change = mc - mb
    ok = np.isfinite(change)
    if np.count_nonzero(ok) < 10:
        return 0.0
    c = change[ok]
    spread = 1.4826 * float(np.median(np.abs(c - np.median(c))))
    noise = float(np.median((vb / nb + vc / nc)[ok]))
    return float(np.sqrt(max(spread * spread - noise, 0.0)))


def years_between(date_baseline: str, date_current: str) -> float:
    """Years (of 365.25 days) from one ISO date to another."""
    import datetime

    d0 = datetime.date.fromisoformat(date_baseline)
    d1 = datetime.date.fromisoformat(date_current)
    return (d1 - d0).days / 365.25
