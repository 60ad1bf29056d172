"""Point records of a scan file to the stored grid: pose, origin offsets and cells, in one pass.

A binary scan (E57) gives its points as records in any order, each with its grid cell (column,
row) and its coordinates in the scanner frame, cartesian or spherical. :func:`scatter_records`
turns a block of records into the store's form (float32 offsets from the scan's origin of the
world point [x y z 1] . M in float64, the same product and rounding as the PTX parser's, so a
scan read from either format stores the same numbers) and writes each into its cell of a block
of whole grid columns. Missing returns (an invalid state, or a zero range) stay NaN.
"""

from __future__ import annotations

import numpy as np

from furnace_wall.tasks._jit import ngjit

__all__ = ["ScatterCounts", "scatter_records"]


class ScatterCounts:
    """What :func:`scatter_records` did with a block's records that fell in its columns."""

    __slots__ = ("collisions", "missing", "written")

    def __init__(self, written: int, missing: int, collisions: int) -> None:
        self.written = written        #: valid points written into an empty cell
        self.missing = missing        #: records that are missing returns (cells left NaN)
        self.collisions = collisions  #: valid points whose cell was already filled (dropped)


@ngjit
def _scatter(a, b, c, spherical, invalid, intensity, rgb, col, row, m, o, c0, c1,
             xyz_out, int_out, rgb_out):  # pragma: no cover - compiled
    m00, m01, m02 = m[0, 0], m[0, 1], m[0, 2]
    m10, m11, m12 = m[1, 0], m[1, 1], m[1, 2]
    m20, m21, m22 = m[2, 0], m[2, 1], m[2, 2]
    m30, m31, m32 = m[3, 0], m[3, 1], m[3, 2]
    o0, o1, o2 = o[0], o[1], o[2]
    has_rgb = rgb.shape[0] == a.shape[0] and rgb_out.shape[0] == xyz_out.shape[0]
    written = 0
    missing = 0
    collisions = 0
    for i in range(a.shape[0]):
        cc = col[i]
        if cc < c0 or cc >= c1:
            continue
        j = cc - c0
        r = row[i]
        if invalid[i] != 0:
            missing += 1
            continue
        if spherical:
            rng = a[i]
            if rng == 0.0:
                missing += 1
                continue
            ce = np.cos(c[i])
            x = rng * ce * np.cos(b[i])
            y = rng * ce * np.sin(b[i])
            z = rng * np.sin(c[i])
        else:
            x = a[i]
            y = b[i]
            z = c[i]
            if x == 0.0 and y == 0.0 and z == 0.0:
                missing += 1
                continue
        if not np.isnan(xyz_out[j, r, 0]):
            collisions += 1
            continue
        wx = x * m00 + y * m10 + z * m20 + m30
        wy = x * m01 + y * m11 + z * m21 + m31
        wz = x * m02 + y * m12 + z * m22 + m32
        xyz_out[j, r, 0] = np.float32(wx - o0)
        xyz_out[j, r, 1] = np.float32(wy - o1)
        xyz_out[j, r, 2] = np.float32(wz - o2)
        int_out[j, r] = intensity[i]
        if has_rgb:
            rgb_out[j, r, 0] = rgb[i, 0]
            rgb_out[j, r, 1] = rgb[i, 1]
            rgb_out[j, r, 2] = rgb[i, 2]
        written += 1
    return written, missing, collisions


def scatter_records(
    coords: tuple[np.ndarray, np.ndarray, np.ndarray],
    *,
    spherical: bool,
    invalid: np.ndarray,
    intensity: np.ndarray,
    rgb: np.ndarray | None,
    column: np.ndarray,
    row: np.ndarray,
    matrix: np.ndarray,
    origin: tuple[float, float, float],
    c0: int,
    xyz_out: np.ndarray,
    intensity_out: np.ndarray,
    rgb_out: np.ndarray | None,
) -> ScatterCounts:
    """Write the records whose column is in the block's columns into the block, in place.

    Parameters
    ----------
    coords : three (n,) float64 arrays
        Scanner-frame ``x, y, z`` (metres), or with ``spherical`` range (metres), azimuth and
        elevation (radians; x = r cos(el) cos(az), y = r cos(el) sin(az), z = r sin(el)).
    invalid : (n,) integer array
        Non-zero: the record is a missing return (E57's invalid state).
    intensity : (n,) float32
        Intensity already scaled to 0..1.
    rgb : (n, 3) uint8 or None
    column, row : (n,) int64
        The record's grid cell (0-based, columns as the store's first axis).
    matrix : (4, 4) float64
        Registration, world = [x y z 1] . M.
    origin : 3 floats
        World metres the stored points are offsets from.
    c0 : int
        The block's first column; its columns are ``[c0, c0 + xyz_out.shape[0])``.
    xyz_out : (ncols, rows, 3) float32, NaN where not filled yet
    intensity_out : (ncols, rows) float32
    rgb_out : (ncols, rows, 3) uint8 or None

    Returns
    -------
    ScatterCounts
        Records written, missing and dropped because their cell was filled (the first
        record of a cell is kept, so the result depends on the file alone).

    Raises
    ------
    ValueError
        Arrays of different lengths or shapes, or a row outside the block.
    """
    a, b, c = (np.ascontiguousarray(v, dtype=np.float64) for v in coords)
    n = a.shape[0]
    col = np.ascontiguousarray(column, dtype=np.int64)
    rw = np.ascontiguousarray(row, dtype=np.int64)
    for name, arr in (("y", b), ("z", c), ("invalid", invalid), ("intensity", intensity),
                      ("column", col), ("row", rw)):
        if arr.shape != (n,):
            raise ValueError(f"{name} has shape {arr.shape}, not ({n},)")
    ncols, rows = xyz_out.shape[:2]
    if xyz_out.dtype != np.float32 or xyz_out.shape[2:] != (3,) or \
            intensity_out.shape != (ncols, rows):
        raise ValueError("the output block must be (columns, rows, 3) float32 and "
                         "(columns, rows) intensity")
    inside = (col >= c0) & (col < c0 + ncols)
    if n and inside.any() and (rw[inside].min() < 0 or rw[inside].max() >= rows):
        raise ValueError(f"a row index is outside the block's {rows} rows")
    rgb_in = np.zeros((0, 3), np.uint8) if rgb is None else np.ascontiguousarray(rgb, np.uint8)
    rgb_o = np.zeros((0, rows, 3), np.uint8) if rgb_out is None else rgb_out
    w, mi, co = _scatter(a, b, c, bool(spherical), np.ascontiguousarray(invalid),
                         np.ascontiguousarray(intensity, dtype=np.float32), rgb_in, col, rw,
                         np.ascontiguousarray(matrix, dtype=np.float64),
                         np.asarray(origin, dtype=np.float64), int(c0), int(c0 + ncols),
                         xyz_out, intensity_out, rgb_o)
    return ScatterCounts(int(w), int(mi), int(co))
