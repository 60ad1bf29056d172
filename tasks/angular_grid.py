"""An unstructured scan's equal-angle grid, rebuilt from its points' azimuth and elevation.

A terrestrial scanner samples an equal-angle grid: column ``j`` at azimuth ``a0 + j da``, row
``i`` at elevation ``e0 - i de`` (row 0 the highest, as PTX and the simulator order rows by
zenith). Software that exports a scan without its row and column indices keeps the points'
directions, so seen from the scanner (the scan's local frame) they still lie on lines of
constant azimuth and constant elevation. The steps are estimated from the data:

1. :func:`estimate_step`: in the sorted angles of a sample, the gaps between neighbours are
   either the scatter inside one grid line (near zero) or the step (or a few steps, where a
   line is empty); the largest jump in the sorted log gaps splits the two, the median of the
   upper group is a first step, and a least-squares fit of angle on lattice index refines step
   and phase over the whole sample.
2. :func:`lattice_index`: every point's index on that lattice and whether it lies within a
   quarter step of it.
3. :func:`grid_from_extents`: the columns that hold points (azimuth is circular: the grid
   starts after the widest run of empty columns, so a 360 degree scan keeps its seam where it
   has none) and the rows between the highest and the lowest.

A cloud whose angles do not fall on lines (merged stations, a cloud seen from a point that is
not its scanner, a synthetic object) raises :class:`NotAGrid` saying which test failed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "OFF_GRID_TOLERANCE",
    "AngularGrid",
    "NotAGrid",
    "circle_lines",
    "estimate_step",
    "grid_cells",
    "grid_from_extents",
    "lattice_index",
    "scanner_angles",
]

TWO_PI = 2.0 * math.pi
#: a point more than this many steps from its lattice line is off the grid
OFF_GRID_TOLERANCE = 0.25
#: the gap between scatter and step must be at least this factor (a real grid's is > 100)
MIN_SPLIT_RATIO = 8.0
#: the coarsest grid step taken (16 lines a turn, the simulator's coarsest), radians
MAX_STEP_RAD = TWO_PI / 16
#: grid lines a sample must span (fewer: its gaps are no step, e.g. a small object's wrap)
MIN_LINES = 4
#: share of a sample that may lie off its lattice
MAX_OFF_GRID = 0.01
#: gaps below this are angles equal to rounding (radians)
_TINY_RAD = 1e-12


class NotAGrid(ValueError):
    """The points do not lie on an equal-angle grid; the message says which test failed."""


@dataclass(frozen=True, slots=True)
class AngularGrid:
    """An equal-angle grid: column ``j`` at azimuth ``azimuth0_rad + j * azimuth_step_rad``
    (mod 2 pi), row ``i`` at elevation ``elevation0_rad - i * elevation_step_rad``."""

    azimuth0_rad: float
    azimuth_step_rad: float
    elevation0_rad: float
    elevation_step_rad: float
    columns: int
    rows: int


def scanner_angles(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Azimuth in [0, 2 pi) and elevation in [-pi/2, pi/2] (radians) of scanner-frame points
    (metres)."""
    az = np.arctan2(y, x)
    az = np.where(az < 0, az + TWO_PI, az)
    el = np.arctan2(z, np.hypot(x, y))
    return az, el


def _wrap(v: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (v + math.pi) % TWO_PI - math.pi


def estimate_step(values_rad: np.ndarray, *, circular: bool, what: str) -> tuple[float, float]:
    """The step and phase (radians) of the lattice the angles lie on (a sample of them).

    Parameters
    ----------
    values_rad : (n,) float64
        Azimuths (``circular``) or elevations of valid points, radians.
    circular : bool
        Azimuth: the angles wrap at 2 pi.
    what : str
        "azimuth" or "elevation", for messages.

    Returns
    -------
    (step_rad, phase_rad)
        Lattice lines at ``phase + k * step``.

    Raises
    ------
    NotAGrid
        Too few points, no clear split between scatter and step, or too many points more than
        :data:`OFF_GRID_TOLERANCE` steps off the fitted lattice.
    """
    v = np.asarray(values_rad, dtype=np.float64)
    if v.size < 16:
        raise NotAGrid(f"{v.size} points are too few to estimate the {what} step")
    s = np.sort(v)
    gaps = np.diff(s)
    if circular:
        gaps = np.append(gaps, s[0] + TWO_PI - s[-1])
    gaps = np.sort(np.maximum(gaps, _TINY_RAD))
    lg = np.log(gaps)
    jumps = np.diff(lg)
    j = int(np.argmax(jumps))
    ratio = float(np.exp(jumps[j]))
    upper = gaps[j + 1:]
    # on a grid, most neighbours share a line: the steps are one gap a line, the others
    # scatter; points with angles all different are no grid however their gaps split
    if ratio < MIN_SPLIT_RATIO or upper.size > v.size // 3 or upper.size < MIN_LINES - 1:
        raise NotAGrid(f"the {what}s do not fall on lines of equal angle (no clear step between "
                       f"neighbouring angles)")
    step0 = float(np.median(upper))
    if step0 > MAX_STEP_RAD:
        raise NotAGrid(f"the {what}s are {math.degrees(step0):.3g} degrees apart: no scanner's "
                       f"grid (at most {math.degrees(MAX_STEP_RAD):.3g})")
    ref = float(s[0])
    rel = v - ref
    if circular:
        rel = _wrap(rel)
    k = np.round(rel / step0)
    # least squares rel = a + step * k: the lattice of the whole sample, not of one gap
    km, rm = k.mean(), rel.mean()
    var = float(((k - km) ** 2).sum())
    step = float(((k - km) * (rel - rm)).sum() / var) if var > 0 else step0
    if not step > 0 or abs(step / step0 - 1) > 0.25:
        step = step0
    a = float(np.median(rel - step * k))
    off = np.abs((rel - a) / step - k) > OFF_GRID_TOLERANCE
    if off.mean() > MAX_OFF_GRID:
        raise NotAGrid(f"{off.mean():.1%} of the points lie off the {what} lines "
                       f"{math.degrees(step):.4g} degrees apart that fit the rest")
    return step, ref + a


def lattice_index(values_rad: np.ndarray, step_rad: float, phase_rad: float, *,
                  circular: bool) -> tuple[np.ndarray, np.ndarray]:
    """Each angle's lattice index (int64; with ``circular``, modulo the lines a full turn
    holds) and whether it lies more than :data:`OFF_GRID_TOLERANCE` steps off its line."""
    rel = np.asarray(values_rad, dtype=np.float64) - phase_rad
    if circular:
        rel = rel % TWO_PI
    q = rel / step_rad
    k = np.round(q)
    off = np.abs(q - k) > OFF_GRID_TOLERANCE
    k = k.astype(np.int64)
    if circular:
        k %= circle_lines(step_rad)
    return k, off


def circle_lines(step_rad: float) -> int:
    """Azimuth lines in a full turn of ``step_rad``."""
    return max(1, int(round(TWO_PI / step_rad)))


def grid_from_extents(azimuth_step_rad: float, azimuth_phase_rad: float,
                      occupied_columns: np.ndarray, elevation_step_rad: float,
                      elevation_phase_rad: float, row_lattice_min: int,
                      row_lattice_max: int) -> AngularGrid:
    """The grid that holds every point: columns from after the widest circular run of empty
    azimuth lines (``occupied_columns``: one bool a line of the turn), rows from the highest
    lattice elevation (``row_lattice_max``) down to the lowest."""
    occ = np.asarray(occupied_columns, dtype=bool)
    m = occ.size
    if not occ.any():
        raise NotAGrid("no point to grid")
    start, empty = _widest_empty_run(occ)
    return AngularGrid(
        azimuth0_rad=float((azimuth_phase_rad + (start or 0) * azimuth_step_rad) % TWO_PI),
        azimuth_step_rad=float(azimuth_step_rad),
        elevation0_rad=float(elevation_phase_rad + row_lattice_max * elevation_step_rad),
        elevation_step_rad=float(elevation_step_rad),
        columns=int(m - empty),
        rows=int(row_lattice_max - row_lattice_min + 1),
    )


def _widest_empty_run(occ: np.ndarray) -> tuple[int | None, int]:
    """The first occupied line after the widest circular run of empty lines, and its length
    (None, 0 when every line is occupied)."""
    if occ.all():
        return None, 0
    m = occ.size
    # rotate so the array starts on an occupied line: no run wraps round
    first = int(np.argmax(occ))
    r = np.roll(occ, -first)
    best_len, best_end = 0, 0
    run = 0
    for i in range(m):
        if not r[i]:
            run += 1
            if run > best_len:
                best_len, best_end = run, i
        else:
            run = 0
    return (best_end + 1 + first) % m, best_len


def grid_cells(az_rad: np.ndarray, el_rad: np.ndarray, grid: AngularGrid,
               circle: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Column and row (int64) of each point on ``grid`` and whether it is off the grid or
    outside it (those get column -1). ``circle``: the azimuth lines of a full turn."""
    kc, off_c = lattice_index(az_rad, grid.azimuth_step_rad, grid.azimuth0_rad, circular=True)
    col = kc % circle
    q = (grid.elevation0_rad - np.asarray(el_rad, dtype=np.float64)) / grid.elevation_step_rad
    row = np.round(q)
    off = off_c | (np.abs(q - row) > OFF_GRID_TOLERANCE)
    row = row.astype(np.int64)
    off |= (col >= grid.columns) | (row < 0) | (row >= grid.rows)
    col = np.where(off, -1, col)
    row = np.where(off, 0, row)
    return col, row, off
