"""What regions are measured on and by: the map grid (:class:`RegionGrid`), the rule
(:class:`RegionRule`: depth, gap, least area), the pixel area on the reference surface, and
the bands a map is cut into (with their halo columns).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

DEFAULT_MIN_DEPTH_M = 0.05   # the inspectors' repair depth
DEFAULT_MIN_AREA_M2 = 0.01
DEFAULT_GAP_M = 0.025        # bridges NaN gaps up to ~5 cm (the sparse top of a furnace)


#: kind name -> sign of the difference
KINDS = {"wearing": 1, "scaffolding": -1}


Evaluate = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]


@dataclass(frozen=True, slots=True)
class RegionGrid:
    """The level-0 map grid: ``n_z`` rows (row 0 lowest z) by ``n_theta`` columns.

    Column ``c`` covers theta in ``[c, c + 1) * pixel_theta_rad``, row ``r`` covers z in
    ``z_min_m + [r, r + 1) * pixel_z_m`` (metres); ``n_theta * pixel_theta_rad`` = 2 pi.
    """

    n_z: int
    n_theta: int
    z_min_m: float
    pixel_z_m: float
    pixel_theta_rad: float

    def __post_init__(self) -> None:
        if self.n_z < 1 or self.n_theta < 1:
            raise ValueError(f"map grid {self.n_z} x {self.n_theta} is empty")
        if not (self.pixel_z_m > 0 and self.pixel_theta_rad > 0):
            raise ValueError("pixel sizes must be > 0")


@dataclass(frozen=True, slots=True)
class RegionRule:
    """What makes a region: depth threshold (m), NaN bridging (pixels), minimum area (m^2)."""

    min_depth_m: float = DEFAULT_MIN_DEPTH_M
    gap_px: int = 1
    min_area_m2: float = DEFAULT_MIN_AREA_M2

    def __post_init__(self) -> None:
        if not self.min_depth_m > 0:
            raise ValueError(f"min_depth_m must be > 0, got {self.min_depth_m!r}")
        if int(self.gap_px) != self.gap_px or self.gap_px < 0:
            raise ValueError(f"gap_px must be an integer >= 0, got {self.gap_px!r}")
        if not self.min_area_m2 >= 0:
            raise ValueError(f"min_area_m2 must be >= 0, got {self.min_area_m2!r}")

    @property
    def halo(self) -> int:
        """Columns of each neighbour a band needs: 2 gap_px (how far the closing and the rim
        rule look), at least 1 (the holes' healthy neighbours)."""
        return max(1, 2 * int(self.gap_px))


def gap_pixels(gap_m: float, pixel_m: float) -> int:
    """The bridging distance ``gap_m`` (metres) in whole pixels of ``pixel_m``, rounded up (0
    only for ``gap_m`` = 0)."""
    if not (gap_m >= 0 and pixel_m > 0):
        raise ValueError(f"gap_m {gap_m!r} must be >= 0 and pixel_m {pixel_m!r} > 0")
    if gap_m == 0:
        return 0
    return max(1, math.ceil(gap_m / pixel_m - 1e-9))


def pixel_area_m2(radius_m: np.ndarray, d_theta: np.ndarray, d_z: np.ndarray,
                  pixel_theta_rad: float, pixel_z_m: float) -> np.ndarray:
    """Area (m^2) on the reference surface r = R(theta, z) of pixels centred where R was taken.

    Parameters
    ----------
    radius_m, d_theta, d_z : arrays
        R (metres), dR/dtheta (metres per radian) and dR/dz (unitless) at the pixel centres.
    pixel_theta_rad, pixel_z_m : float
        Pixel size in theta (radians) and z (metres).

    Returns
    -------
    ndarray
        ``R * pixel_theta_rad * pixel_z_m * sqrt(1 + R_z^2 + (R_theta / R)^2)``, float64.
    """
    r = np.asarray(radius_m, dtype=np.float64)
    rt = np.asarray(d_theta, dtype=np.float64)
    rz = np.asarray(d_z, dtype=np.float64)
    return r * (pixel_theta_rad * pixel_z_m) * np.sqrt(1.0 + rz * rz + (rt / r) ** 2)


def band_layout(n_theta: int, band_cols: int) -> list[tuple[int, int]]:
    """Column ranges ``[c0, c1)`` of bands of ``band_cols`` columns (the last may be narrower)."""
    if band_cols < 1:
        raise ValueError(f"band_cols must be >= 1, got {band_cols}")
    return [(c0, min(c0 + band_cols, n_theta)) for c0 in range(0, n_theta, band_cols)]


def halo_columns(c0: int, c1: int, halo: int, n_theta: int) -> np.ndarray:
    """Map columns (mod ``n_theta``) of band ``[c0, c1)`` with ``halo`` columns on each side."""
    return np.arange(c0 - halo, c1 + halo, dtype=np.int64) % n_theta
