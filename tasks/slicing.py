"""Wireframe slicing: section points where a scan grid's edges cross horizontal planes (paper 2.1).

A scan is a grid ``xyz`` of shape (columns, rows, 3), float64 world metres, one column per
azimuth step and one row per zenith step. A point is *missing* when any of its three coordinates
is not finite (the PTX reader writes NaN for a missing return). Seen as a wireframe the grid has

- *vertical* edges (c, j)-(c, j+1), along a column, and
- *horizontal* edges (c, j)-(c+1, j), along a row.

The last column and the first column of a 360-degree scan are **not** joined: the wrap-around
edges are left out, so a full scan loses one column of horizontal edges (a strip of about one
grid step out of thousands), and a tile never needs data from the other end of the grid.

Edges are skipped when they touch a missing point or when they are **depth jumps**. An edge of
length L is a jump when L > ``jump_factor`` * s, where s is the local spacing: the shorter of the
two neighbouring edges on the same grid line (for (c, j)-(c, j+1): (c, j-1)-(c, j) and
(c, j+1)-(c, j+2); for (c, j)-(c+1, j): (c-1, j)-(c, j) and (c+1, j)-(c+2, j)), ignoring
neighbours that are missing or outside the grid; an edge with no valid neighbour is kept. At an
occluder's silhouette one edge is long and at least one neighbour short (taking the *shorter*
neighbour also catches occluders one point wide, whose two silhouette edges are both long); at
grazing incidence, high on the wall, all edges along the line grow together and are kept. The
test is done on squared lengths, L^2 > jump_factor^2 * s^2. ``jump_factor=inf`` keeps every
edge.

An edge (a, b) with heights za, zb crosses plane k (at height z_k = k * h, h = ``interval_m``,
world z, any integer k) when min(za, zb) < z_k <= max(za, zb): a vertex exactly on a plane is
counted once where the wall passes through the plane (it is counted twice at a local maximum
of the grid line and not at all at a local minimum, as any half-open rule does). The planes are
found exactly: K(z) = max{k : float(k) * h <= z} is computed once per vertex (floor(z / h)
corrected with the same inequality), and the edge crosses planes K(min) + 1 ... K(max). So the
result depends only on the two endpoint values, never on which tile computed it. Each crossing
gives one section point by linear interpolation from the edge's first endpoint a (the one with
the smaller grid index): t = (z_k - za) / (zb - za), x = xa + t (xb - xa), y likewise, and
z = z_k exactly. An edge longer than h gives one point per plane crossed.

Tiles. The pipeline slices columns in tiles. A tile owns columns [c0, c1) and is given the block
``xyz[lo:hi]`` with (lo, hi) = :func:`tile_block_range` (c0, c1, columns), a halo of one column
before and two after, enough for the horizontal edges (c1-1, c1) and their neighbour spacing. It
emits the vertical edges of its columns and the horizontal edges (c, c+1) for owned c with
c + 1 < columns. Output order is canonical: column, then row, then the vertical edge before the
horizontal one, then plane ascending; so the tiles' outputs concatenated in tile order equal the
whole-grid output bit for bit, for any tile width.

Kernels: on several numba threads, two passes over the owned columns (count the crossings of
each column, prefix sum, fill an exactly sized output), ``prange`` over chunks of 16 columns; on
one thread (a Dask worker), one pass that writes each column in turn, into outputs that grow
as needed. Each column's plane floors K(z) are computed once (a vectorised
loop) and reused by its left neighbour's horizontal edges; edge lengths and the jump test are
evaluated only for edges that cross a plane. Each column writes only its own output range, so
the output does not depend on the number of threads or on the chunking.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numba as nb
import numpy as np

from furnace_wall.tasks._jit import ngjit, ngjit_parallel

__all__ = ["Sections", "slice_grid", "sort_by_plane", "sort_offsets_by_plane", "tile_block_range"]

#: Largest |z| / interval accepted: plane numbers and their heights stay exact in float64.
_MAX_PLANE_INDEX = 2.0**50
#: Plane floor of a missing point.
_MISSING = np.iinfo(np.int64).min
#: Columns per parallel work item (a column's plane floors are shared with its left neighbour).
_CHUNK = 16


@dataclass(frozen=True, slots=True)
class Sections:
    """Section points of a scan grid (or part of one), in canonical or plane order.

    Attributes
    ----------
    xyz : np.ndarray
        (n, 3) float64, world metres; ``xyz[:, 2] == plane * interval_m`` exactly.
    plane : np.ndarray
        (n,) int64, plane number k (z = k * interval_m).
    column : np.ndarray
        (n,) int32, absolute grid column of the edge's first endpoint.
    """

    xyz: np.ndarray
    plane: np.ndarray
    column: np.ndarray

    def __post_init__(self) -> None:
        n = self.plane.shape[0]
        if self.xyz.shape != (n, 3) or self.column.shape != (n,):
            raise ValueError(
                f"Sections arrays disagree: xyz {self.xyz.shape}, plane {self.plane.shape}, "
                f"column {self.column.shape}"
            )

    def __len__(self) -> int:
        return int(self.plane.shape[0])

    @classmethod
    def empty(cls) -> Sections:
        """No section points."""
        return cls(np.empty((0, 3)), np.empty(0, np.int64), np.empty(0, np.int32))

    @classmethod
    def concatenate(cls, parts: Sequence[Sections]) -> Sections:
        """The parts one after the other (tile outputs in tile order give the whole grid's)."""
        if not parts:
            return cls.empty()
        return cls(
            np.concatenate([p.xyz for p in parts]),
            np.concatenate([p.plane for p in parts]),
            np.concatenate([p.column for p in parts]),
        )


def tile_block_range(c0: int, c1: int, columns: int) -> tuple[int, int]:
    """The grid columns [lo, hi) a tile owning columns [c0, c1) must be given.

    Parameters
    ----------
    c0, c1 : int
        The owned columns, ``0 <= c0 <= c1 <= columns``.
    columns : int
        Columns of the whole grid.

    Returns
    -------
    (lo, hi) : tuple of int
        ``lo = max(c0 - 1, 0)``, ``hi = min(c1 + 2, columns)``.

    Raises
    ------
    ValueError
        When the owned range is not inside the grid.
    """
    c0, c1, columns = int(c0), int(c1), int(columns)
    if not 0 <= c0 <= c1 <= columns:
        raise ValueError(f"owned columns [{c0}, {c1}) are not inside a grid of {columns} columns")
    return max(c0 - 1, 0), min(c1 + 2, columns)


# --------------------------------------------------------------------------------------------
# kernels


@ngjit
def _point_ok(p: np.ndarray, j: int) -> bool:
    """Whether point j of column view p (rows, 3) has three finite coordinates."""
    return math.isfinite(p[j, 0]) and math.isfinite(p[j, 1]) and math.isfinite(p[j, 2])


@ngjit
def _plane_floors(p: np.ndarray, h: float, inv_h: float, out: np.ndarray, o: np.ndarray) -> bool:
    """K(z) = max{k : k * h <= z} of each point of column view p into out (_MISSING if missing),
    z the world height ``o[2] + p[j, 2]`` (p: offsets from ``o``, or world metres and o = 0).

    Returns True when a valid point has |z| / h >= 2**50 (out is then meaningless). Below that
    bound floor(z * inv_h) is within one of K (the rounding of z * inv_h and of k * h are each
    under 1/4 in units of h), so one correction step each way makes it exact; both steps use
    the same test as the plane rule, float(k) * h <= z, and no branch, so the loop vectorises.
    """
    bad = False
    o2 = o[2]
    for j in range(p.shape[0]):
        x = p[j, 0]
        y = p[j, 1]
        z = o2 + p[j, 2]
        ok = (x - x) + (y - y) + (z - z) == 0.0  # all three finite (inf - inf and NaN are NaN)
        q = z * inv_h
        bad |= ok & (abs(q) >= _MAX_PLANE_INDEX)
        kf = np.floor(q) if ok else 0.0
        kf += 1.0 if (kf + 1.0) * h <= z else 0.0
        kf -= 1.0 if kf * h > z else 0.0
        out[j] = np.int64(kf) if ok else _MISSING
    return bad


@ngjit
def _len2(p: np.ndarray, i: int, q: np.ndarray, j: int, o: np.ndarray) -> float:
    """Squared distance between point i of column view p and point j of q (world metres: each
    coordinate ``o[k] + p[i, k]`` first, as the points' world values are)."""
    dx = (o[0] + q[j, 0]) - (o[0] + p[i, 0])
    dy = (o[1] + q[j, 1]) - (o[1] + p[i, 1])
    dz = (o[2] + q[j, 2]) - (o[2] + p[i, 2])
    return dx * dx + dy * dy + dz * dz


@ngjit
def _is_jump(e2: float, n1: float, n2: float, f2: float) -> bool:
    """Edge of squared length e2 against neighbours n1, n2 (negative = absent)."""
    if n1 < 0.0:
        if n2 < 0.0:
            return False
        s2 = n2
    elif n2 < 0.0:
        s2 = n1
    else:
        s2 = min(n1, n2)
    return e2 > f2 * s2


@ngjit
def _emit(p, i, q, j, k_p, k_q, h, c, n, out_xyz, out_plane, out_col, o):  # noqa: ANN001
    """Write the crossings of edge (p[i], q[j]) from row n on; return the next free row."""
    xa = o[0] + p[i, 0]
    ya = o[1] + p[i, 1]
    za = o[2] + p[i, 2]
    dx = (o[0] + q[j, 0]) - xa
    dy = (o[1] + q[j, 1]) - ya
    dz = (o[2] + q[j, 2]) - za
    for k in range(min(k_p, k_q) + 1, max(k_p, k_q) + 1):
        zk = k * h
        t = (zk - za) / dz
        out_xyz[n, 0] = xa + t * dx
        out_xyz[n, 1] = ya + t * dy
        out_xyz[n, 2] = zk
        out_plane[n] = k
        out_col[n] = c
        n += 1
    return n


@ngjit
def _slice_column(block, b, c, total, h, f2, kc, kn, fill, start,  # noqa: ANN001
                  out_xyz, out_plane, out_col, o):
    """Count (fill=False) or write (fill=True) the crossings of column c (block column b).

    kc and kn hold the plane floors of columns c and c + 1 (see ``_plane_floors``). Returns the
    number of crossings; when writing, -1 as soon as one would go past the outputs' rows (the
    rows written so far are then to be written again, into larger outputs).
    """
    cap = out_plane.shape[0]
    rows = block.shape[1]
    col = block[b]
    has_next = c + 1 < total
    has_left = c >= 1
    has_right2 = c + 2 < total
    nxt = block[b + 1] if has_next else col
    left = block[b - 1] if has_left else col
    right2 = block[b + 2] if has_right2 else col
    n = start
    for j in range(rows):
        k_a = kc[j]
        if k_a == _MISSING:
            continue
        # vertical edge (c, j)-(c, j+1)
        if j + 1 < rows:
            k_b = kc[j + 1]
            if k_b != k_a and k_b != _MISSING:
                e2 = _len2(col, j, col, j + 1, o)
                n1 = -1.0
                if j >= 1 and kc[j - 1] != _MISSING:
                    n1 = _len2(col, j - 1, col, j, o)
                n2 = -1.0
                if j + 2 < rows and kc[j + 2] != _MISSING:
                    n2 = _len2(col, j + 1, col, j + 2, o)
                if not _is_jump(e2, n1, n2, f2):
                    if fill:
                        if n + abs(k_b - k_a) > cap:
                            return -1
                        n = _emit(col, j, col, j + 1, k_a, k_b, h, c, n,
                                  out_xyz, out_plane, out_col, o)
                    else:
                        n += abs(k_b - k_a)
        # horizontal edge (c, j)-(c+1, j)
        if has_next:
            k_h = kn[j]
            if k_h != k_a and k_h != _MISSING:
                e2 = _len2(col, j, nxt, j, o)
                n1 = -1.0
                if has_left and _point_ok(left, j):
                    n1 = _len2(left, j, col, j, o)
                n2 = -1.0
                if has_right2 and _point_ok(right2, j):
                    n2 = _len2(nxt, j, right2, j, o)
                if not _is_jump(e2, n1, n2, f2):
                    if fill:
                        if n + abs(k_h - k_a) > cap:
                            return -1
                        n = _emit(col, j, nxt, j, k_a, k_h, h, c, n,
                                  out_xyz, out_plane, out_col, o)
                    else:
                        n += abs(k_h - k_a)
    return n - start


@ngjit
def _slice_chunk(block, b0, c0, i0, i1, total, h, inv_h, f2, fill, counts, starts,  # noqa: ANN001
                 out_xyz, out_plane, out_col, o):
    """Owned columns c0 + i0 ... c0 + i1 - 1 in order, each column's plane floors found once.

    Count pass (fill=False): counts[i] = crossings of column c0 + i, or -1 when a point of the
    column or the next one is too far from z = 0. Fill pass: write from starts[i] on.
    """
    rows = block.shape[1]
    kc = np.empty(rows, np.int64)
    kn = np.empty(rows, np.int64)
    bad = _plane_floors(block[b0 + i0], h, inv_h, kc, o)
    for i in range(i0, i1):
        c = c0 + i
        if c + 1 < total:
            bad |= _plane_floors(block[b0 + i + 1], h, inv_h, kn, o)
        if bad:
            counts[i] = -1
            return
        n = _slice_column(block, b0 + i, c, total, h, f2, kc, kn, fill,
                          starts[i] if fill else 0, out_xyz, out_plane, out_col, o)
        if not fill:
            counts[i] = n
        kc, kn = kn, kc


@ngjit_parallel
def _count_sections(block, b0, c0, n_owned, total, h, inv_h, f2, counts, o):  # noqa: ANN001
    """Crossings of each owned column into counts (-1: z out of range), chunks in parallel."""
    out_xyz = np.empty((0, 3))
    out_plane = np.empty(0, np.int64)
    out_col = np.empty(0, np.int32)
    n_chunks = (n_owned + _CHUNK - 1) // _CHUNK
    for ch in nb.prange(n_chunks):
        _slice_chunk(block, b0, c0, ch * _CHUNK, min(ch * _CHUNK + _CHUNK, n_owned), total, h,
                     inv_h, f2, False, counts, counts, out_xyz, out_plane, out_col, o)


@ngjit_parallel
def _fill_sections(block, b0, c0, n_owned, total, h, inv_h, f2, starts,  # noqa: ANN001
                   out_xyz, out_plane, out_col, o):
    """Write each owned column's crossings from its start row on, chunks in parallel."""
    n_chunks = (n_owned + _CHUNK - 1) // _CHUNK
    for ch in nb.prange(n_chunks):
        _slice_chunk(block, b0, c0, ch * _CHUNK, min(ch * _CHUNK + _CHUNK, n_owned), total, h,
                     inv_h, f2, True, starts, starts, out_xyz, out_plane, out_col, o)


@ngjit
def _slice_sequential(block, b0, c0, n_owned, total, h, inv_h, f2, cap, o):  # noqa: ANN001
    """One pass column by column on one thread: each column's plane floors found once and its
    crossings written straight into outputs that grow by doubling from ``cap`` rows (a column
    that would overflow them is written again after they grew). Returns (xyz, plane, column, n,
    bad) with ``bad`` the first owned column (0-based) whose floors are out of range, or -1."""
    rows = block.shape[1]
    out_xyz = np.empty((cap, 3))
    out_plane = np.empty(cap, np.int64)
    out_col = np.empty(cap, np.int32)
    kc = np.empty(rows, np.int64)
    kn = np.empty(rows, np.int64)
    bad = _plane_floors(block[b0], h, inv_h, kc, o)
    n = 0
    for i in range(n_owned):
        c = c0 + i
        if c + 1 < total:
            bad |= _plane_floors(block[b0 + i + 1], h, inv_h, kn, o)
        if bad:
            return out_xyz, out_plane, out_col, n, i
        m = _slice_column(block, b0 + i, c, total, h, f2, kc, kn, True, n,
                          out_xyz, out_plane, out_col, o)
        while m < 0:  # the outputs were full: grow them, and write the column again
            grown = 2 * out_plane.shape[0] + rows
            xyz2 = np.empty((grown, 3))
            plane2 = np.empty(grown, np.int64)
            col2 = np.empty(grown, np.int32)
            xyz2[:n] = out_xyz[:n]
            plane2[:n] = out_plane[:n]
            col2[:n] = out_col[:n]
            out_xyz, out_plane, out_col = xyz2, plane2, col2
            m = _slice_column(block, b0 + i, c, total, h, f2, kc, kn, True, n,
                              out_xyz, out_plane, out_col, o)
        n += m
        kc, kn = kn, kc
    return out_xyz, out_plane, out_col, n, -1


@ngjit
def _scatter_by_plane(xyz, plane, column, k_min, starts, out_xyz, out_plane, out_col):  # noqa: ANN001, E501
    """Stable counting sort by plane: row i goes to the next free row of its plane."""
    nxt = starts.copy()
    for i in range(plane.shape[0]):
        p = plane[i] - k_min
        r = nxt[p]
        nxt[p] = r + 1
        out_xyz[r, 0] = xyz[i, 0]
        out_xyz[r, 1] = xyz[i, 1]
        out_xyz[r, 2] = xyz[i, 2]
        out_plane[r] = plane[i]
        out_col[r] = column[i]


@ngjit
def _scatter_offsets_by_plane(xyz, plane, k_min, starts, o, out):  # noqa: ANN001
    """Stable counting sort by plane of the points alone, each as float32 xyz - o."""
    nxt = starts.copy()
    o0, o1, o2 = o[0], o[1], o[2]
    for i in range(plane.shape[0]):
        p = plane[i] - k_min
        r = nxt[p]
        nxt[p] = r + 1
        out[r, 0] = np.float32(xyz[i, 0] - o0)
        out[r, 1] = np.float32(xyz[i, 1] - o1)
        out[r, 2] = np.float32(xyz[i, 2] - o2)


# --------------------------------------------------------------------------------------------
# wrappers


def slice_grid(
    block: np.ndarray,
    *,
    interval_m: float = 0.05,
    jump_factor: float = 4.0,
    owned: tuple[int, int] | None = None,
    block_start: int = 0,
    total_columns: int | None = None,
    origin: Sequence[float] | None = None,
) -> Sections:
    """Section points of a scan grid's wireframe with the planes z = k * interval_m.

    Parameters
    ----------
    block : np.ndarray
        (m, rows, 3) world metres, the grid columns [block_start, block_start + m); NaN (any
        non-finite coordinate) marks a missing point. Float arrays are converted to C-contiguous
        float64 (no copy when already so). With ``origin``: float32 offsets from it, as the
        store keeps points (each point is then ``origin + float64(offset)``, computed as the
        kernel reads it: the same sections as from those world points, bit for bit, without
        the float64 block).
    interval_m : float
        Plane spacing h, metres (> 0).
    jump_factor : float
        An edge longer than ``jump_factor`` times its shorter valid neighbour on the same grid
        line is a depth jump and skipped (> 0; ``inf`` keeps every edge).
    owned : (int, int), optional
        Absolute columns [c0, c1) to emit; the block must cover
        ``tile_block_range(c0, c1, total_columns)``. Default: every column of the block.
    block_start : int
        Absolute grid column of ``block[0]``.
    total_columns : int, optional
        Columns of the whole grid. Default: ``block_start + m`` (the block reaches the end).
    origin : (3,) floats, optional
        World metres the offsets of ``block`` are from.

    Returns
    -------
    Sections
        In canonical order: column, row, vertical edge before horizontal, plane ascending.

    Raises
    ------
    TypeError
        When ``block`` is not a floating-point array.
    ValueError
        On a bad shape, parameter or owned range, a block that does not cover the owned
        columns' halo, or a point whose |z| / interval_m is 2**50 or more.
    """
    arr = np.asarray(block)
    if not np.issubdtype(arr.dtype, np.floating):
        raise TypeError(f"block must hold floats (world metres), not {arr.dtype}")
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise ValueError(f"block must have shape (columns, rows, 3), not {arr.shape}")
    if origin is None:
        arr = np.ascontiguousarray(arr, dtype=np.float64)
        o = np.zeros(3)
    else:
        arr = np.ascontiguousarray(arr, dtype=np.float32)
        o = np.asarray(origin, dtype=np.float64).reshape(3)
        if not np.isfinite(o).all():
            raise ValueError(f"origin must be finite world metres, not {origin!r}")
    h = float(interval_m)
    if not (math.isfinite(h) and h > 0.0):
        raise ValueError(f"interval_m must be a positive number of metres, not {interval_m!r}")
    f = float(jump_factor)
    if not f > 0.0:
        raise ValueError(f"jump_factor must be positive, not {jump_factor!r}")
    m, rows = arr.shape[0], arr.shape[1]
    start = int(block_start)
    total = start + m if total_columns is None else int(total_columns)
    if total > np.iinfo(np.int32).max:
        raise ValueError(f"a grid of {total} columns does not fit int32 column numbers")
    if start < 0 or start + m > total:
        raise ValueError(
            f"block of {m} columns at column {start} does not fit a grid of {total} columns"
        )
    c0, c1 = (start, start + m) if owned is None else (int(owned[0]), int(owned[1]))
    lo, hi = tile_block_range(c0, c1, total)
    if c1 > c0 and (lo < start or hi > start + m):
        raise ValueError(
            f"owned columns [{c0}, {c1}) need grid columns [{lo}, {hi}), but the block holds "
            f"[{start}, {start + m})"
        )
    n_owned = c1 - c0
    if n_owned == 0 or rows == 0:
        return Sections.empty()

    inv_h = 1.0 / h
    f2 = f * f
    b0 = c0 - start
    if nb.get_num_threads() == 1:
        # one thread (a Dask worker's): one pass, each column written once (faster than the
        # two passes: ``benchmarks/bench_ingest.py``); the outputs start at half the grid
        # points (the simulated furnaces give 30-50 %) and grow when a tile gives more
        out_xyz, out_plane, out_col, n, bad_i = _slice_sequential(
            arr, b0, c0, n_owned, total, h, inv_h, f2, n_owned * rows // 2 + 1024, o)
        if bad_i >= 0:
            _raise_far(c0 + int(bad_i), h)
        return Sections(out_xyz[:n], out_plane[:n], out_col[:n])
    counts = np.zeros(n_owned, np.int64)
    _count_sections(arr, b0, c0, n_owned, total, h, inv_h, f2, counts, o)
    bad = np.flatnonzero(counts < 0)
    if bad.size:
        _raise_far(c0 + int(bad[0]), h)
    starts = np.zeros(n_owned + 1, np.int64)
    np.cumsum(counts, out=starts[1:])
    n = int(starts[-1])
    out_xyz = np.empty((n, 3))
    out_plane = np.empty(n, np.int64)
    out_col = np.empty(n, np.int32)
    if n:
        _fill_sections(arr, b0, c0, n_owned, total, h, inv_h, f2, starts, out_xyz, out_plane,
                       out_col, o)
    return Sections(out_xyz, out_plane, out_col)


def _plane_counts(plane: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """(points per plane k_min ... k_max, each plane's first row in plane order, k_min)."""
    k_min = int(plane.min())
    counts = np.bincount(plane - k_min).astype(np.int64, copy=False)
    starts = np.zeros(counts.size, np.int64)
    np.cumsum(counts[:-1], out=starts[1:])
    return counts, starts, k_min


def _raise_far(c: int, h: float) -> None:
    raise ValueError(
        f"column {c} or {c + 1} has a height too far from 0 for planes every {h} m "
        f"(|z| / interval_m >= 2**50)"
    )


def sort_by_plane(s: Sections) -> tuple[Sections, np.ndarray, int]:
    """Section points stably sorted by plane, for a CSR-by-plane store.

    Parameters
    ----------
    s : Sections
        Any order (canonical order gives points of a plane in column, row order).

    Returns
    -------
    sorted : Sections
        The same points, plane ascending, ties in their input order.
    counts : np.ndarray
        (k_max - k_min + 1,) int64, points per plane k_min ... k_max (zeros for empty planes);
        empty when there are no points.
    k_min : int
        The lowest plane number (0 when there are no points).
    """
    n = len(s)
    if n == 0:
        return s, np.zeros(0, np.int64), 0
    plane = np.ascontiguousarray(s.plane, dtype=np.int64)
    counts, starts, k_min = _plane_counts(plane)
    out_xyz = np.empty((n, 3))
    out_plane = np.empty(n, np.int64)
    out_col = np.empty(n, np.int32)
    _scatter_by_plane(np.ascontiguousarray(s.xyz, dtype=np.float64), plane,
                      np.ascontiguousarray(s.column, dtype=np.int32), k_min, starts,
                      out_xyz, out_plane, out_col)
    return Sections(out_xyz, out_plane, out_col), counts, k_min


def sort_offsets_by_plane(s: Sections, origin: Sequence[float]) -> tuple[np.ndarray, np.ndarray, int]:
    """The points of :func:`sort_by_plane`'s order alone, as float32 offsets from ``origin``.

    What the sections store keeps (``xyz - origin`` in float64, rounded to float32 once), in
    one pass and without the plane and column arrays: a sections tile staged this way is half
    the bytes of float64 world metres, and its readers use the offsets as they are.

    Parameters
    ----------
    s : Sections
        Any order.
    origin : sequence of 3 floats
        World metres.

    Returns
    -------
    offsets : np.ndarray
        (n, 3) float32, plane ascending, ties in their input order.
    counts, k_min
        As :func:`sort_by_plane`'s.
    """
    o = np.asarray(origin, dtype=np.float64)
    if o.shape != (3,):
        raise ValueError(f"origin must be 3 world coordinates, not shape {o.shape}")
    n = len(s)
    if n == 0:
        return np.empty((0, 3), np.float32), np.zeros(0, np.int64), 0
    plane = np.ascontiguousarray(s.plane, dtype=np.int64)
    counts, starts, k_min = _plane_counts(plane)
    out = np.empty((n, 3), np.float32)
    _scatter_offsets_by_plane(np.ascontiguousarray(s.xyz, dtype=np.float64), plane, k_min, starts,
                              o, out)
    return out, counts, k_min
