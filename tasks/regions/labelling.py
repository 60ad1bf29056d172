"""Labelling one band of a map (:func:`label_band`): the pixel classes (mask, bridge, gaps, rim),
the components of the bridged mask, and the holes a region encloses, with the square
filters and chessboard distances they are made of.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy import ndimage

from furnace_wall.tasks._jit import ngjit


@ngjit
def _window_rows(src, g, need_all, out):  # pragma: no cover - compiled
    """out[r, c] = any / all of src[r, c - g .. c + g] (window clipped to the row)."""
    h, w = src.shape
    for r in range(h):
        count = 0
        for c in range(min(g, w)):
            count += src[r, c]
        for c in range(w):
            hi = c + g
            if hi < w:
                count += src[r, hi]
            lo = c - g - 1
            if lo >= 0:
                count -= src[r, lo]
            if need_all:
                out[r, c] = count == min(hi, w - 1) - max(lo, -1)
            else:
                out[r, c] = count > 0


@ngjit
def _window_cols(src, g, need_all, out):  # pragma: no cover - compiled
    """out[r, c] = any / all of src[r - g .. r + g, c] (window clipped to the column)."""
    h, w = src.shape
    count = np.zeros(w, dtype=np.int32)
    for r in range(min(g, h)):
        for c in range(w):
            count[c] += src[r, c]
    for r in range(h):
        hi = r + g
        if hi < h:
            for c in range(w):
                count[c] += src[hi, c]
        lo = r - g - 1
        if lo >= 0:
            for c in range(w):
                count[c] -= src[lo, c]
        size = min(hi, h - 1) - max(lo, -1)
        if need_all:
            for c in range(w):
                out[r, c] = count[c] == size
        else:
            for c in range(w):
                out[r, c] = count[c] > 0


def square_filter(mask: np.ndarray, gap_px: int, *, erode: bool) -> np.ndarray:
    """Binary dilation (``erode`` False) or erosion by the (2 gap_px + 1)^2 square.

    The square is clipped to the array (outside pixels are ignored: a pixel near the edge is
    dilated from / eroded by the pixels that exist), the same as
    ``scipy.ndimage.maximum_filter(mode="constant", cval=0)`` for the dilation and
    ``minimum_filter(mode="nearest")`` for the erosion.

    Parameters
    ----------
    mask : ndarray
        2-D bool array.
    gap_px : int
        Half the square's side (pixels, >= 0).

    Returns
    -------
    ndarray
        2-D bool array of the same shape.
    """
    mask = np.ascontiguousarray(mask, dtype=bool)
    if mask.ndim != 2:
        raise ValueError(f"mask must be 2-D, got shape {mask.shape}")
    if gap_px < 0:
        raise ValueError(f"gap_px must be >= 0, got {gap_px}")
    if gap_px == 0:
        return mask.copy()
    tmp = np.empty(mask.shape, dtype=np.uint8)
    _window_rows(mask.view(np.uint8), int(gap_px), bool(erode), tmp)
    out = np.empty(mask.shape, dtype=np.uint8)
    _window_cols(tmp, int(gap_px), bool(erode), out)
    return out.view(bool)


class BandLabels(NamedTuple):
    """Pixel classes of one band and kind (all (n_z, width), the band's own columns)."""

    labels: np.ndarray      # int32 components of B, 1..n (0 = not in B)
    n: int
    observed: np.ndarray    # bool, M
    filled: np.ndarray      # bool, NaN pixels of the closing of M or of the rim
    holes: np.ndarray       # int32 4-connected components of the other NaN pixels, 1..n_holes
    n_holes: int
    hole_bad: np.ndarray    # (n_holes + 1,) bool: touches the top/bottom row or a healthy pixel
    #: (n_z,) uint8: 0 only on rows that hold neither a footprint pixel nor a pixel of a good
    #: hole, which the footprint and hole passes may skip (a nonzero row may hold neither);
    #: None: every row is scanned
    rows: np.ndarray | None = None


_EIGHT = np.ones((3, 3), dtype=bool)
_FOUR = ndimage.generate_binary_structure(2, 1)


def label_band(block: np.ndarray, *, halo: int, sign: int, min_depth_m: float,
               gap_px: int) -> BandLabels:
    """Classify and label one kind's pixels in a band (see the module docstring for the rules).

    Parameters
    ----------
    block : ndarray
        (n_z, width + 2 halo) differences (metres, NaN = not observed): the band's columns with
        ``halo`` columns of its neighbours on each side (periodic in theta).
    halo : int
        Columns on each side; at least max(1, 2 gap_px) for the result to equal the whole map's.
    sign : int
        +1 wearing (d >= min_depth_m), -1 scaffolding (d <= -min_depth_m).
    min_depth_m : float
        The depth threshold (metres, > 0).
    gap_px : int
        Half the side of the square that bridges and fills NaN gaps (pixels, >= 0).

    Returns
    -------
    BandLabels
    """
    block = np.asarray(block)
    if block.ndim != 2:
        raise ValueError(f"block must be 2-D, got shape {block.shape}")
    if sign not in (1, -1):
        raise ValueError(f"sign must be +1 or -1, got {sign!r}")
    if halo < max(1, 2 * gap_px):
        raise ValueError(f"halo {halo} is less than max(1, 2 * gap_px = {2 * gap_px})")
    width = block.shape[1] - 2 * halo
    if width < 1:
        raise ValueError(f"block of {block.shape[1]} columns has no core inside halo {halo}")
    mask = np.empty(block.shape, dtype=np.uint8)
    _threshold(block, float(sign), float(min_depth_m), mask)
    shape = (block.shape[0], width)
    if not mask.any():
        # nothing past the depth: no component, so no hole can belong to one
        zeros = np.zeros(shape, dtype=np.int32)
        return BandLabels(zeros, 0, np.zeros(shape, dtype=np.bool_),
                          np.zeros(shape, dtype=np.bool_), zeros, 0, np.ones(1, dtype=np.bool_),
                          np.zeros(shape[0], dtype=np.uint8))
    observed = np.empty(shape, dtype=np.bool_)
    filled = np.empty(shape, dtype=np.bool_)
    bridged = np.empty(shape, dtype=np.bool_)
    unfilled = np.empty(shape, dtype=np.bool_)
    # B lies in the active row runs (the whole band when gap_px is 0)
    runs = active_row_runs(mask, gap_px) if gap_px > 0 else [(0, block.shape[0])]
    if gap_px > 0:
        if sum(b - a for a, b in runs) < block.shape[0]:
            # the rows far from every past-depth pixel: no class but unfilled NaN
            observed[:] = False
            filled[:] = False
            bridged[:] = False
            np.logical_not(np.isfinite(block[:, halo:halo + width]), out=unfilled)
        for a, b in runs:
            _classify_rows(block[a:b], mask[a:b], gap_px, halo, observed[a:b], filled[a:b],
                           bridged[a:b], unfilled[a:b])
    else:
        _classify_no_gap(block, mask, halo, observed, filled, bridged, unfilled)
    labels, n = _label_runs(bridged, runs)
    del bridged
    # holes: the other unobserved pixels, 4-connected (see _label_holes)
    holes = np.zeros(shape, dtype=np.int32)
    candidate = np.empty(shape, dtype=np.uint8)
    foot = (observed | filled).view(np.uint8)
    edges = block[:, [halo - 1, halo + width]]
    edge_ok = ~(np.isfinite(edges) & (mask[:, [halo - 1, halo + width]] == 0))
    need = (foot.any(axis=1) | unfilled.all(axis=1)).view(np.uint8)
    count = int(_hole_candidates(unfilled.view(np.uint8), foot, edge_ok.view(np.uint8), need,
                                 candidate))
    del foot
    bad = np.ones(count + 2, dtype=np.bool_)
    n_holes = int(_label_holes(unfilled, candidate, count, holes, bad))
    del unfilled, candidate
    # a row without footprint pixels that is not unfilled from border to border has no
    # candidate (need = 0): its only hole labels are the bad one of the border columns
    return BandLabels(labels, n, observed, filled, holes, n_holes, bad[:n_holes + 1].copy(),
                      need)


def active_row_runs(mask: np.ndarray, gap_px: int) -> list[tuple[int, int]]:
    """Runs ``[a, b)`` of the rows within ``3 gap_px + 2`` of a row with a nonzero ``mask``
    pixel, merged where they touch (empty when the mask is).

    Outside them the classes are known without distances: a pixel there is more than 2 g + 1
    rows from every past-depth pixel (so not observed, filled or bridged), and inside them the
    distances that decide a class (dist_M <= g, and dist_H <= 2 g where dist_M <= g) only look
    at rows of the same run. So classifying each run as a block of its own gives the classes of
    the whole band, and a sparse map (most of its rows far from deterioration) skips most of the
    distance transforms."""
    margin = 3 * int(gap_px) + 2
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return []
    starts = np.maximum(rows - margin, 0)
    stops = np.minimum(rows + margin + 1, mask.shape[0])
    breaks = np.flatnonzero(starts[1:] > stops[:-1])
    firsts = np.concatenate([[0], breaks + 1])
    lasts = np.concatenate([breaks, [rows.size - 1]])
    return [(int(starts[i]), int(stops[j])) for i, j in zip(firsts, lasts, strict=True)]


def _label_runs(bridged: np.ndarray, runs: list[tuple[int, int]]) -> tuple[np.ndarray, int]:
    """8-connected labels of ``bridged`` (nonzero only inside ``runs``, which no component
    crosses), numbered in raster order as one labelling of the whole array numbers them."""
    labels = np.zeros(bridged.shape, dtype=np.int32)
    n = 0
    for a, b in runs:
        part = labels[a:b]
        k = int(ndimage.label(bridged[a:b], structure=_EIGHT, output=part))
        if n and k:
            part[part > 0] += n
        n += k
    return labels, n


def _classify_rows(block: np.ndarray, mask: np.ndarray, gap_px: int, halo: int,
                   observed: np.ndarray, filled: np.ndarray, bridged: np.ndarray,
                   unfilled: np.ndarray) -> None:
    """The pixel classes of a block of whole rows (``gap_px`` > 0), written into the views."""
    # dist_M (capped at 2 g + 1): dil(M) = dist_M <= g; the closing erodes that by g
    cap = 2 * gap_px + 1
    d_mask = _chebyshev(mask, cap)
    dil = d_mask <= gap_px
    closed = square_filter(dil, gap_px, erode=True).view(np.uint8)
    del dil
    healthy = np.empty(block.shape, dtype=np.uint8)
    _healthy(block, mask, healthy)
    d_healthy = _chebyshev(healthy, cap)
    del healthy
    _classify(block, mask, d_mask, d_healthy, closed, gap_px, halo, observed, filled,
              bridged, unfilled)


def _active_rows(bl: BandLabels) -> np.ndarray:
    return np.ones(bl.labels.shape[0], dtype=np.uint8) if bl.rows is None else bl.rows


def _hole_neighbours(bl: BandLabels) -> np.ndarray:
    """(k, 2) unique (hole, component) pairs: a candidate hole pixel 4-next to a footprint pixel
    of the component, inside the band."""
    rows = _active_rows(bl)
    count = _hole_pairs(bl.holes, bl.labels, bl.observed, bl.filled, bl.hole_bad, rows,
                        np.empty(0, dtype=np.int64), bl.n + 1)
    codes = np.empty(count, dtype=np.int64)
    _hole_pairs(bl.holes, bl.labels, bl.observed, bl.filled, bl.hole_bad, rows, codes, bl.n + 1)
    u = np.unique(codes)
    big = np.int64(bl.n + 1)
    return np.stack([u // big, u % big], axis=1)


@ngjit
def _threshold(block, sign, min_depth, out):  # pragma: no cover - compiled
    """out = 1 where the finite difference times sign is >= min_depth."""
    h, w = block.shape
    for r in range(h):
        for c in range(w):
            v = block[r, c]
            out[r, c] = 1 if (np.isfinite(v) and v * sign >= min_depth) else 0


@ngjit
def _healthy(block, mask, out):  # pragma: no cover - compiled
    """out = 1 on observed pixels that are not past the depth."""
    h, w = block.shape
    for r in range(h):
        for c in range(w):
            out[r, c] = np.uint8(np.isfinite(block[r, c])) & np.uint8(mask[r, c] == 0)


@ngjit
def _classify(block, mask, d_mask, d_healthy, closed, g, halo, observed, filled, bridged,
              unfilled):  # pragma: no cover - compiled
    """Core pixel classes: M; NaN & (closing | nearer); M | (NaN & dil); the other NaN. With
    dil = dist_M <= g and nearer = dist_M <= g & dist_M < dist_H <= 2 g."""
    h, w = observed.shape
    g2 = 2 * g
    for r in range(h):
        b = block[r, halo:halo + w]
        m = mask[r, halo:halo + w]
        dm = d_mask[r, halo:halo + w]
        dh = d_healthy[r, halo:halo + w]
        cl = closed[r, halo:halo + w]
        ob = observed[r]
        fi = filled[r]
        br = bridged[r]
        un = unfilled[r]
        for c in range(w):
            nan = not np.isfinite(b[c])
            near_m = dm[c] <= g
            nearer = near_m & (dm[c] < dh[c]) & (dh[c] <= g2)
            fill = nan & ((cl[c] != 0) | nearer)
            mm = m[c] != 0
            ob[c] = mm
            fi[c] = fill
            br[c] = mm | (nan & near_m)
            un[c] = nan & (not fill)


@ngjit
def _classify_no_gap(block, mask, halo, observed, filled, bridged,
                     unfilled):  # pragma: no cover - compiled
    """The classes for gap 0: no filling or bridging."""
    h, w = observed.shape
    for r in range(h):
        for c in range(w):
            mm = mask[r, c + halo] != 0
            observed[r, c] = mm
            filled[r, c] = False
            bridged[r, c] = mm
            unfilled[r, c] = not np.isfinite(block[r, c + halo])


@ngjit
def _chebyshev_rows(src, cap, out):  # pragma: no cover - compiled
    """out[r, c] = min(cap, distance along row r to the nearest nonzero src pixel): two sweeps
    (faster here than any branch-free or windowed form measured)."""
    h, w = src.shape
    top = out.dtype.type(cap)
    for r in range(h):
        s = src[r]
        o = out[r]
        d = top
        for c in range(w):
            if s[c]:
                d = 0
            elif d < top:
                d += 1
            o[c] = d
        d = top
        for c in range(w - 1, -1, -1):
            if s[c]:
                d = 0
            elif d < top:
                d += 1
            if d < o[c]:
                o[c] = d


@ngjit
def _chebyshev_cols(hd, cap, out):  # pragma: no cover - compiled
    """out[r, c] = min over |j| < cap of max(|j|, hd[r + j, c]) (rows inside the array)."""
    h, w = hd.shape
    for r in range(h):
        for c in range(w):
            out[r, c] = hd[r, c]
    for j in range(1, cap):
        jj = out.dtype.type(j)
        for r in range(h):
            o = out[r]
            if r - j >= 0:
                a = hd[r - j]
                for c in range(w):
                    o[c] = min(o[c], max(a[c], jj))
            if r + j < h:
                b = hd[r + j]
                for c in range(w):
                    o[c] = min(o[c], max(b[c], jj))


def _chebyshev(src: np.ndarray, cap: int) -> np.ndarray:
    """Capped chessboard distance to the nonzero pixels of a 2-D uint8 array (uint8 output when
    ``cap`` fits it, else uint16). Separable: the distance along each row, then the minimum over
    the rows within ``cap`` of max(row offset, that distance), which is exactly
    min over sources of max(|dr|, |dc|)."""
    dtype = np.uint8 if cap <= 254 else np.uint16
    along = np.empty(src.shape, dtype=dtype)
    _chebyshev_rows(src, cap, along)
    out = np.empty(src.shape, dtype=dtype)
    _chebyshev_cols(along, cap, out)
    return out


def chessboard_distance(mask: np.ndarray, cap: int) -> np.ndarray:
    """Chessboard (max(|dr|, |dc|)) distance of every pixel to the nearest True pixel, capped.

    Parameters
    ----------
    mask : ndarray
        2-D bool array (the sources).
    cap : int
        Distances above ``cap`` (pixels, 1..65534) are returned as ``cap``; so is every pixel
        when there is no source.

    Returns
    -------
    ndarray
        uint16 array of the same shape (pixels; the array's edges are not crossed).
    """
    mask = np.asarray(mask, dtype=bool)
    if mask.ndim != 2:
        raise ValueError(f"mask must be 2-D, got shape {mask.shape}")
    if not 1 <= cap <= 65534:
        raise ValueError(f"cap must be in 1..65534, got {cap}")
    return _chebyshev(np.ascontiguousarray(mask).view(np.uint8), int(cap)).astype(np.uint16)


@ngjit
def _hole_candidates(unfilled, foot, edge_ok, need, cand):  # pragma: no cover - compiled
    """cand = the candidate pixels C (see above; uint8 0/1 inputs: unfilled, footprint, and per
    row whether the halo pixel past each border column is not healthy); returns how many.

    ``need[r]`` is 0 on rows with no footprint pixel that are not unfilled from border to
    border: a candidate's row runs end at footprint pixels or at the borders, so such a row
    has none, and only the column states pass through it."""
    h, w = unfilled.shape
    one = np.uint8(1)
    # down the rows: the run above ends at a footprint pixel (state of the pixel above), ...
    state = np.zeros(w, dtype=np.uint8)
    for r in range(h):
        u = unfilled[r]
        o = cand[r]
        if r > 0:
            up = unfilled[r - 1]
            fp = foot[r - 1]
            for c in range(w):
                state[c] = (up[c] & state[c]) | ((one - up[c]) & fp[c])
        if need[r] == 0:
            o[:] = 0
            continue
        for c in range(w):
            o[c] = u[c] & state[c]
        # ... along the row: the run on the left ends at a footprint pixel or the border
        ok = edge_ok[r, 0]
        for c in range(1, w):
            ok = (u[c - 1] & ok) | ((one - u[c - 1]) & foot[r, c - 1])
            o[c] &= ok
        o[0] &= edge_ok[r, 0]
    # up the rows: the run below; right to left: the run on the right
    state[:] = 0
    n = 0
    for r in range(h - 1, -1, -1):
        o = cand[r]
        u = unfilled[r]
        if r < h - 1:
            dn = unfilled[r + 1]
            fd = foot[r + 1]
            for c in range(w):
                state[c] = (dn[c] & state[c]) | ((one - dn[c]) & fd[c])
        if need[r] == 0:
            continue
        for c in range(w):
            o[c] &= state[c]
        ok = edge_ok[r, 1]
        o[w - 1] &= ok
        for c in range(w - 2, -1, -1):
            ok = (u[c + 1] & ok) | ((one - u[c + 1]) & foot[r, c + 1])
            o[c] &= ok
        for c in range(w):
            n += o[c]
    return n


@ngjit
def _label_holes(unfilled, cand, count, holes, bad):  # pragma: no cover - compiled
    """Label the components of C 1..k (4-connected, numbered in raster order of their first
    pixel), bad[k] when next to an unfilled pixel outside C; label k + 1 (bad) on the unfilled
    pixels outside C in the border columns, if any. Returns the number of labels."""
    h, w = unfilled.shape
    stack = np.empty(max(count, 1), dtype=np.int64)
    k = 0
    if count > 0:
        for r0 in range(h):
            for c0 in range(w):
                if cand[r0, c0] == 0 or holes[r0, c0] != 0:
                    continue
                k += 1
                bad[k] = False
                holes[r0, c0] = k
                top = 0
                stack[top] = r0 * w + c0
                top += 1
                while top > 0:
                    top -= 1
                    r = stack[top] // w
                    c = stack[top] % w
                    for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
                        rr = r + dr
                        cc = c + dc
                        if rr < 0 or rr >= h or cc < 0 or cc >= w or not unfilled[rr, cc]:
                            continue
                        if cand[rr, cc] == 0:
                            bad[k] = True
                        elif holes[rr, cc] == 0:
                            holes[rr, cc] = k
                            stack[top] = rr * w + cc
                            top += 1
    outside = k + 1
    used = False
    for r in range(h):
        for c in (0, w - 1):
            if unfilled[r, c] and cand[r, c] == 0:
                holes[r, c] = outside
                used = True
    if used:
        bad[outside] = True
        return outside
    return k


@ngjit
def _hole_pairs(holes, labels, observed, filled, bad, active, out,
                big):  # pragma: no cover - compiled
    """Codes hole * big + label of candidate-hole pixels 4-next to footprint pixels (inside the
    band), on the ``active`` rows only; returns how many (writes them when ``out`` is large
    enough)."""
    h, w = holes.shape
    n = 0
    for r in range(h):
        if active[r] == 0:
            continue
        for c in range(w):
            k = holes[r, c]
            if k == 0 or bad[k]:
                continue
            for rr, cc in ((r - 1, c), (r + 1, c), (r, c - 1), (r, c + 1)):
                if 0 <= rr < h and 0 <= cc < w and (observed[rr, cc] or filled[rr, cc]):
                    if n < out.size:
                        out[n] = np.int64(k) * big + labels[rr, cc]
                    n += 1
    return n


@ngjit
def _select_pixels(labels, observed, filled, holes, target, active, r0, r1, rows, cols,
                   lab):  # pragma: no cover - compiled
    """Footprint pixels (and owned hole pixels) of the ``active`` rows of [r0, r1): row,
    column and accumulator label; returns how many (writes them when the outputs are large
    enough)."""
    w = labels.shape[1]
    n = 0
    for r in range(r0, r1):
        if active[r] == 0:
            continue
        for c in range(w):
            k = labels[r, c]
            if k > 0 and (observed[r, c] or filled[r, c]):
                t = np.int64(k)
            else:
                t = target[holes[r, c]]
            if t > 0:
                if n < rows.size:
                    rows[n] = r
                    cols[n] = c
                    lab[n] = t
                n += 1
    return n
