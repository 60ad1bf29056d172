"""Merging the bands' partials into regions (:func:`merge_partials`: union-finds across the band
borders, periodic in theta, that unroll a region crossing theta = 0 and find rings), their
numbering, and the regions of a whole map in memory (:func:`regions_of_map`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from furnace_wall.tasks.regions.grid import (
    KINDS,
    Evaluate,
    RegionGrid,
    RegionRule,
    band_layout,
    halo_columns,
)
from furnace_wall.tasks.regions.measures import (
    _A_FILL,
    _A_OBS,
    _C_MAX,
    _C_MIN,
    _N_FILL,
    _N_OBS,
    _NONE,
    _R_MAX,
    _R_MIN,
    _S_COL,
    N_SUMS,
    BandPartials,
    Parts,
    Region,
    _finish,
    band_partials,
)


class _OffsetUnionFind:
    """Union-find whose nodes carry a column offset relative to their root (unrolling theta)."""

    def __init__(self, n: int) -> None:
        self.parent = list(range(n))
        self.offset = [0] * n          # column offset of a node relative to its parent
        self.ring = [False] * n

    def find(self, x: int) -> tuple[int, int]:
        path = []
        while self.parent[x] != x:
            path.append(x)
            x = self.parent[x]
        root, total = x, 0
        for node in reversed(path):        # from just below the root downwards
            total += self.offset[node]
            self.offset[node] = total
            self.parent[node] = root
        return root, (self.offset[path[0]] if path else 0)

    def union(self, i: int, j: int, delta: int) -> None:
        """Join i and j with pos(j) = pos(i) + delta (columns)."""
        ri, oi = self.find(i)
        rj, oj = self.find(j)
        if ri == rj:
            if oj - oi != delta:
                self.ring[ri] = True
            return
        self.parent[rj] = ri
        self.offset[rj] = oi + delta - oj
        self.ring[ri] = self.ring[ri] or self.ring[rj]


def _border_pairs(right: np.ndarray, left: np.ndarray, *, diagonal: bool) -> np.ndarray:
    """(k, 2) unique 0-based pairs (i, j): entry i of ``right`` next to entry j of ``left``
    across a border (same row, and the rows above / below when ``diagonal``)."""
    pairs = []
    n = right.size
    for dr in ((-1, 0, 1) if diagonal else (0,)):
        a = right[max(0, -dr):n - max(0, dr)]
        b = left[max(0, dr):n - max(0, -dr)]
        both = (a > 0) & (b > 0)
        pairs.append(np.stack([a[both], b[both]], axis=1))
    allp = np.concatenate(pairs).astype(np.int64) - 1
    return np.unique(allp, axis=0) if allp.size else allp.reshape(0, 2)


class _Total:
    """Running exact totals of one region while its parts are gathered."""

    __slots__ = ("s", "n_obs", "n_fill", "r_min", "r_max", "c_min", "c_max", "dmax")

    def __init__(self) -> None:
        self.s = [0] * N_SUMS
        self.n_obs = self.n_fill = 0
        self.r_min, self.r_max, self.c_min, self.c_max = _NONE, -1, _NONE, -_NONE
        self.dmax = 0.0

    def add(self, parts: Parts, i: int, col0: int, off: int) -> None:
        """Add part i of a band starting at map column col0, unrolled by ``off`` columns."""
        row = parts.sums[i]
        it = parts.ints[i]
        for q in range(N_SUMS):
            self.s[q] += int(row[q])
        self.s[_S_COL] += (col0 + off) * (int(row[_A_OBS]) + int(row[_A_FILL]))
        self.n_obs += int(it[_N_OBS])
        self.n_fill += int(it[_N_FILL])
        if it[_N_OBS] + it[_N_FILL] > 0:
            self.r_min = min(self.r_min, int(it[_R_MIN]))
            self.r_max = max(self.r_max, int(it[_R_MAX]))
            self.c_min = min(self.c_min, int(it[_C_MIN]) + off)
            self.c_max = max(self.c_max, int(it[_C_MAX]) + off)
        self.dmax = max(self.dmax, float(parts.dmax[i]))


def merge_partials(bands: Sequence[BandPartials], grid: RegionGrid,
                   rule: RegionRule) -> list[Region]:
    """Join one kind's band partials across band borders (and theta = 0) into regions.

    Parameters
    ----------
    bands : sequence of BandPartials
        One kind's results of every band, in column order, covering ``[0, grid.n_theta)``.
    grid, rule
        As given to :func:`band_partials`.

    Returns
    -------
    list of Region
        The bands' finished regions and the merged ones (unordered: see
        :func:`number_regions`).
    """
    if not bands:
        return []
    kinds = {b.kind for b in bands}
    if len(kinds) != 1:
        raise ValueError(f"merge_partials got several kinds: {sorted(kinds)}")
    kind = kinds.pop()
    c = 0
    for b in bands:
        if b.col0 != c:
            raise ValueError(f"bands do not tile the map: a band starts at {b.col0}, not {c}")
        c = b.col1
    if c != grid.n_theta:
        raise ValueError(f"bands end at column {c}, the map has {grid.n_theta}")
    regions = [r for b in bands for r in b.regions]
    nb = len(bands)
    base = np.cumsum([0] + [b.parts.size for b in bands])
    hbase = np.cumsum([0] + [b.holes.size for b in bands])
    if base[-1] == 0:
        return regions
    uf = _OffsetUnionFind(int(base[-1]))
    hf = _OffsetUnionFind(int(hbase[-1]))
    # (hole, part, delta): pos(part) = pos(hole) + delta
    adjacency = [(int(hbase[k] + h), int(base[k] + p), 0)
                 for k, b in enumerate(bands) for h, p in b.hole_adj]
    for k in range(nb):
        nxt = (k + 1) % nb
        delta = grid.n_theta if nxt == 0 else 0
        a, b = bands[k], bands[nxt]
        for i, j in _border_pairs(a.right, b.left, diagonal=True):
            uf.union(int(base[k] + i), int(base[nxt] + j), delta)
        for i, j in _border_pairs(a.hole_right, b.hole_left, diagonal=False):
            hf.union(int(hbase[k] + i), int(hbase[nxt] + j), delta)
        adjacency += [(int(hbase[k] + i), int(base[nxt] + j), delta)
                      for i, j in _border_pairs(a.hole_right, b.foot_left, diagonal=False)]
        adjacency += [(int(hbase[nxt] + j), int(base[k] + i), -delta)
                      for i, j in _border_pairs(a.foot_right, b.hole_left, diagonal=False)]
    totals: dict[int, _Total] = {}
    for k, b in enumerate(bands):
        for i in range(b.parts.size):
            root, off = uf.find(int(base[k] + i))
            totals.setdefault(root, _Total()).add(b.parts, i, b.col0, off)
    # holes: valid when no member is bad and every neighbour is in one region
    hole_bad: dict[int, bool] = {}
    for k, b in enumerate(bands):
        for i in range(b.holes.size):
            root, _ = hf.find(int(hbase[k] + i))
            hole_bad[root] = hole_bad.get(root, False) or bool(b.hole_bad[i])
    owner: dict[int, tuple[int, int] | None] = {}
    for h, p, delta in adjacency:
        hroot, hoff = hf.find(h)
        proot, poff = uf.find(p)
        # pos(hole root) - pos(region root), from this neighbour pair
        rel = poff - delta - hoff
        if hroot not in owner:
            owner[hroot] = (proot, rel)
        elif owner[hroot] is not None and owner[hroot][0] != proot:  # type: ignore[index]
            owner[hroot] = None
    for k, b in enumerate(bands):
        for i in range(b.holes.size):
            hroot, hoff = hf.find(int(hbase[k] + i))
            got = owner.get(hroot)
            if got is None or hole_bad[hroot]:
                continue
            proot, rel = got
            totals[proot].add(b.holes, i, b.col0, hoff + rel)
    for root, t in totals.items():
        if t.n_obs == 0:
            continue
        shift = -(t.c_min // grid.n_theta) * grid.n_theta      # c_min into [0, n_theta)
        t.s[_S_COL] += shift * (t.s[_A_OBS] + t.s[_A_FILL])
        reg = _finish(kind, t.s, t.n_obs, t.n_fill, t.r_min, t.r_max, t.c_min + shift,
                      t.c_max + shift, t.dmax, uf.ring[root], grid, rule)
        if reg is not None:
            regions.append(reg)
    return regions


def number_regions(regions: Sequence[Region]) -> list[dict[str, Any]]:
    """Region records sorted by volume (largest first), numbered 1, 2, ..."""
    ordered = sorted(regions, key=Region.sort_key)
    return [r.to_dict(i + 1) for i, r in enumerate(ordered)]


def regions_of_map(diff: np.ndarray, grid: RegionGrid, rule: RegionRule, evaluate: Evaluate,
                   *, band_cols: int | None = None,
                   kinds: Sequence[str] = tuple(KINDS)) -> list[dict[str, Any]]:
    """The numbered regions of a whole map held in memory, labelled band by band.

    Parameters
    ----------
    diff : ndarray
        (n_z, n_theta) level-0 differences (metres, NaN = not observed).
    grid, rule, evaluate
        As for :func:`band_partials`.
    band_cols : int, optional
        Band width in columns (default: the whole map as one band). The result does not depend
        on it.
    kinds : sequence of str
        Which kinds to extract (default both).

    Returns
    -------
    list of dict
        :meth:`Region.to_dict` records, largest volume first, ids 1, 2, ...
    """
    diff = np.asarray(diff)
    if diff.shape != (grid.n_z, grid.n_theta):
        raise ValueError(f"map shape {diff.shape} is not the grid's {(grid.n_z, grid.n_theta)}")
    layout = band_layout(grid.n_theta, band_cols or grid.n_theta)
    found: list[Region] = []
    for kind in kinds:
        bands = [band_partials(diff[:, halo_columns(c0, c1, rule.halo, grid.n_theta)],
                               col0=c0, grid=grid, rule=rule, kind=kind, evaluate=evaluate)
                 for c0, c1 in layout]
        found += merge_partials(bands, grid, rule)
    return number_regions(found)
