"""Naive pure-Python reference implementations of the ``tasks`` kernels, for tests on tiny inputs.

Each kernel's reference sits in its own clearly named function(s); they favour the plainest
reading of the definition over speed.
"""

from __future__ import annotations

import math

import numpy as np

# --------------------------------------------------------------------------------------------
# furnace_wall.tasks.slicing


def _slicing_point(xyz: np.ndarray, c: int, j: int) -> tuple[float, float, float] | None:
    """Grid point (c, j) as a tuple, or None when it is outside the grid or missing."""
    cols, rows = xyz.shape[0], xyz.shape[1]
    if not (0 <= c < cols and 0 <= j < rows):
        return None
    p = tuple(float(v) for v in xyz[c, j])
    if not all(math.isfinite(v) for v in p):
        return None
    return p  # type: ignore[return-value]


def _slicing_edge_length(xyz: np.ndarray, a: tuple[int, int], b: tuple[int, int]) -> float | None:
    pa = _slicing_point(xyz, *a)
    pb = _slicing_point(xyz, *b)
    if pa is None or pb is None:
        return None
    return math.dist(pa, pb)


def _slicing_planes(za: float, zb: float, h: float) -> list[int]:
    """Every integer k with min(za, zb) < k * h <= max(za, zb), by trying each candidate."""
    lo, hi = min(za, zb), max(za, zb)
    return [k for k in range(math.floor(lo / h) - 3, math.floor(hi / h) + 4) if lo < k * h <= hi]


def slice_grid_naive(
    xyz: np.ndarray, interval_m: float = 0.05, jump_factor: float = 4.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Section points of the whole grid's wireframe: (xyz (n, 3), plane (n,), column (n,)).

    Canonical order: column, row, vertical edge before horizontal edge, plane ascending. An edge
    is skipped when it touches a missing point or is longer than ``jump_factor`` times the
    shorter of its valid neighbours on the same grid line.
    """
    cols, rows = xyz.shape[0], xyz.shape[1]
    h = interval_m
    pts: list[tuple[float, float, float]] = []
    planes: list[int] = []
    columns: list[int] = []

    def edge(a: tuple[int, int], b: tuple[int, int], before: tuple[int, int],
             after: tuple[int, int], c: int) -> None:
        length = _slicing_edge_length(xyz, a, b)
        if length is None:
            return
        neighbours = [n for n in (_slicing_edge_length(xyz, before, a),
                                  _slicing_edge_length(xyz, b, after)) if n is not None]
        if neighbours and length > jump_factor * min(neighbours):
            return
        xa, ya, za = _slicing_point(xyz, *a)  # type: ignore[misc]
        xb, yb, zb = _slicing_point(xyz, *b)  # type: ignore[misc]
        for k in _slicing_planes(za, zb, h):
            zk = k * h
            t = (zk - za) / (zb - za)
            pts.append((xa + t * (xb - xa), ya + t * (yb - ya), zk))
            planes.append(k)
            columns.append(c)

    for c in range(cols):
        for j in range(rows):
            if j + 1 < rows:
                edge((c, j), (c, j + 1), (c, j - 1), (c, j + 2), c)
            if c + 1 < cols:
                edge((c, j), (c + 1, j), (c - 1, j), (c + 2, j), c)
    return (np.array(pts, dtype=np.float64).reshape(-1, 3), np.array(planes, dtype=np.int64),
            np.array(columns, dtype=np.int32))


# --------------------------------------------------------------------------------------------
# furnace_wall.tasks.fill


def fill_nearest_naive(values: np.ndarray, counts: np.ndarray, max_radius_px: int,
                       neighbours: int) -> np.ndarray:
    """The whole map filled by the definition, theta (columns) periodic: each measured pixel's
    spacing from the sorted distances to every other measured pixel, each unmeasured pixel's
    candidates compared one by one."""
    n_z, n_t = values.shape
    meas = [(i, j) for i in range(n_z) for j in range(n_t) if counts[i, j] > 0]

    def d2(a: tuple[int, int], b: tuple[int, int]) -> int:
        dj = abs(a[1] - b[1])
        dj = min(dj, n_t - dj)
        return (a[0] - b[0]) ** 2 + dj * dj

    spacing = {}
    for p in meas:
        ds = sorted(d2(p, q) for q in meas if q != p)
        kth = ds[neighbours - 1] if len(ds) >= neighbours else None
        spacing[p] = kth if kth is not None and kth <= max_radius_px**2 else 0
    out = np.where(counts > 0, values, np.nan).astype(np.float32)
    for i in range(n_z):
        for j in range(n_t):
            if counts[i, j] > 0:
                continue
            best = None
            for p in meas:
                dd = d2((i, j), p)
                if spacing[p] == 0 or dd > spacing[p]:
                    continue
                v = float(values[p]) + 0.0
                key = (dd, abs(v), v)
                if best is None or key < best:
                    best = key
            if best is not None:
                out[i, j] = best[2]
    return out
