"""Outlines of a pixel mask as polygons along the pixel edges (for GeoJSON).

A mask's outline is the set of pixel edges between a pixel of the mask and one outside it.
Each such edge is directed with the mask on its left (a pixel's own square runs
counter-clockwise, in (column, row) coordinates with the row axis up), and the edges are
joined end to start into closed rings; where two rings touch at a corner (pixels meeting only
diagonally) the ring turns so as to keep the pixel on its left, so rings never cross and
pixels that touch only at a corner are separate parts. Rings running counter-clockwise
(positive area) are outer boundaries, clockwise ones are holes, each given to the smallest
outer ring around it. Vertices are pixel corners: ``(col, row)`` is the corner at the left
and bottom of pixel ``(row, col)``; straight runs keep only their ends.

The polygons then cover exactly the mask's pixels: a pixel centre is inside (even-odd over
all the rings of its polygon) if and only if the pixel is in the mask.
"""

from __future__ import annotations

import numpy as np

__all__ = ["mask_polygons"]

# direction (d_col, d_row) -> index; the turn order tried at a vertex: left, straight, right
_DIRS = ((1, 0), (0, 1), (-1, 0), (0, -1))


def _edges(mask: np.ndarray) -> dict[tuple[int, int], list[tuple[int, int]]]:
    """Directed boundary edges, mask on the left, by start vertex: start -> [direction]."""
    m = np.pad(mask.astype(bool), 1)
    inner = m[1:-1, 1:-1]
    out: dict[tuple[int, int], list[tuple[int, int]]] = {}

    def add(rows: np.ndarray, cols: np.ndarray, dc: int, dr: int, oc: int, orow: int) -> None:
        for r, c in zip(rows.tolist(), cols.tolist(), strict=True):
            out.setdefault((c + oc, r + orow), []).append((dc, dr))

    # bottom side (row below outside): runs +col from (c, r); right side: +row from (c+1, r);
    # top side: -col from (c+1, r+1); left side: -row from (c, r+1)
    r, c = np.nonzero(inner & ~m[:-2, 1:-1])
    add(r, c, 1, 0, 0, 0)
    r, c = np.nonzero(inner & ~m[1:-1, 2:])
    add(r, c, 0, 1, 1, 0)
    r, c = np.nonzero(inner & ~m[2:, 1:-1])
    add(r, c, -1, 0, 1, 1)
    r, c = np.nonzero(inner & ~m[1:-1, :-2])
    add(r, c, 0, -1, 0, 1)
    return out


def _rings(mask: np.ndarray) -> list[list[tuple[int, int]]]:
    edges = _edges(mask)
    rings = []
    for start in sorted(edges):
        while edges.get(start):
            d0 = edges[start].pop(0)
            ring = [start]
            d, v = d0, (start[0] + d0[0], start[1] + d0[1])
            while True:
                options = list(edges.get(v, ()))
                if v == start:
                    options.append(d0)  # closing the ring is one of the ways on
                k = _DIRS.index(d)
                # the left turn first, then straight, then right: the pixel stays on the left
                nd = next(_DIRS[(k + t) % 4] for t in (1, 0, 3) if _DIRS[(k + t) % 4] in options)
                if v == start and nd == d0:
                    break
                ring.append(v)
                edges[v].remove(nd)
                d, v = nd, (v[0] + nd[0], v[1] + nd[1])
            rings.append(_corners(ring))
    return rings


def _corners(ring: list[tuple[int, int]]) -> list[tuple[int, int]]:
    """The ring without the vertices inside straight runs, closed (first = last)."""
    n = len(ring)
    keep = []
    for i in range(n):
        a, b, c = ring[i - 1], ring[i], ring[(i + 1) % n]
        if (b[0] - a[0]) * (c[1] - b[1]) - (b[1] - a[1]) * (c[0] - b[0]) != 0:
            keep.append(b)
    return [*keep, keep[0]]


def _area2(ring: list[tuple[int, int]]) -> int:
    return sum(x0 * y1 - x1 * y0 for (x0, y0), (x1, y1) in zip(ring[:-1], ring[1:], strict=True))


def _inside(point: tuple[float, float], ring: list[tuple[int, int]]) -> bool:
    x, y = point
    hit = False
    for (x0, y0), (x1, y1) in zip(ring[:-1], ring[1:], strict=True):
        if (y0 > y) != (y1 > y) and x < x0 + (y - y0) * (x1 - x0) / (y1 - y0):
            hit = not hit
    return hit


def mask_polygons(mask: np.ndarray) -> list[list[list[tuple[int, int]]]]:
    """The polygons of a 2-D mask: each a list of closed rings, the outer one first
    (counter-clockwise), then its holes (clockwise), vertices ``(col, row)`` pixel corners.

    Parameters
    ----------
    mask : ndarray
        2-D boolean (row 0 at the bottom).

    Returns
    -------
    list
        One polygon per part of the mask (4-connected, holes given to the part around them).
    """
    mask = np.asarray(mask, dtype=bool)
    if mask.ndim != 2:
        raise ValueError(f"mask must be 2-D, got shape {mask.shape}")
    rings = _rings(mask)
    outer = [r for r in rings if _area2(r) > 0]
    holes = [r for r in rings if _area2(r) < 0]
    polygons: list[list[list[tuple[int, int]]]] = [[r] for r in outer]
    for h in holes:
        # a point just inside the hole: beside its first edge, on the side away from the mask
        (x0, y0), (x1, y1) = h[0], h[1]
        probe = ((x0 + x1) / 2 + (y1 - y0) * -0.5 / max(abs(x1 - x0) + abs(y1 - y0), 1),
                 (y0 + y1) / 2 + (x1 - x0) * 0.5 / max(abs(x1 - x0) + abs(y1 - y0), 1))
        around = [i for i, r in enumerate(outer) if _inside(probe, r)]
        best = min(around, key=lambda i: _area2(outer[i]))
        polygons[best].append(h)
    return polygons
