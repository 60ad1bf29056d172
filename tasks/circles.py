"""Per-plane circle fits of section points: RANSAC with 3-point samples, then least squares.

Each horizontal plane's section points (x, y, world metres) are fitted with one circle, the wall's
section (paper section 2.1):

1. **RANSAC.** A deterministic subsample of at most ``sample_cap`` points of the plane (every
   ``n / sample_cap``-th point, so the whole plane is spread over it) is scored against
   up to ``iterations`` circles through 3 random subsample points; a point is an inlier when its
   distance to the circle differs from the radius by at most ``band_m``. The circle with the most
   inliers wins (the first one on ties). The hypotheses stop early once, at the best circle's
   inlier fraction w, one of them would have been three inliers with probability 1 - 1e-6
   (N = log(1e-6) / log(1 - w^3), at least 32).
2. **Refinement** on *all* points of the plane: the inliers of the RANSAC circle get an algebraic
   (Kasa) fit, then a geometric least-squares fit (Gauss-Newton on the distances to the circle);
   the inliers are selected again about the new circle and the geometric fit repeated until the
   inlier count stops changing (at most ``_REFINE_ROUNDS`` rounds).

3. **Sector refinement** (beyond the paper, ``sector_window_m > 0``): a wall distorted by more
   than the band (the paper's 0.5 m case) is not a circle, and the band's inliers are then only
   the arcs of the section that happen to lie near one, so the circle, and the centre line
   through the circles, lean towards those arcs. The plane is cut into ``_SECTORS`` angular
   sectors about the refined centre; each sector with points within ``sector_window_m`` of the
   circle gives one point at the median radius and mean angle of its wall points (the outermost
   radial bin, one band wide, holding at least 30 % of the fullest bin's points, with a bin
   either side: the wall is the outermost dense surface, inner structures lie inside, junk
   beyond it is sparse); a sector whose wall bin holds fewer than a quarter of the median
   sector's points is dropped (a few junk points where the wall was not seen, as beyond a
   partial arc, are no wall: one such sector with a lump moved a 200 degree arc's centre by
   decimetres); an algebraic circle through the sector points (sectors more than 3 MADs
   off dropped once) is the mean circle of the whole section, whose centre a symmetric
   distortion does not move. Inner structures, narrow in angle, move a sector median at most.
   Repeated up to ``_SECTOR_ROUNDS`` times until the circle moves by < 10 um (the sectors are
   cut about the current centre), on every k-th point so at most ``_SECTOR_POINTS`` are used.
   Inlier counts (and ``ok``) stay those of step 2, about the band.

The random numbers of a plane come from a splitmix64 stream seeded from ``(seed, plane id)``, so a
plane's result never depends on which other planes are fitted in the same call or in what order.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from furnace_wall.tasks._jit import ngjit, ngjit_ieee

__all__ = ["CircleFits", "fit_circles"]

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_REFINE_ROUNDS = 6
_GN_ITERATIONS = 30
#: RANSAC stops once a sample of three inliers of the best circle so far has been drawn with
#: this probability (Fischler and Bolles' rule; at least ``_MIN_ITERATIONS`` hypotheses): with
#: 90 % inliers, as most planes of a furnace have, 32 hypotheses instead of 256
_MISS = 1e-6
_MIN_ITERATIONS = 32


@dataclass(frozen=True, slots=True)
class CircleFits:
    """One circle per plane (world metres); planes that failed have NaN centre and radius."""

    plane: np.ndarray  # (m,) int64 plane id (``plane_ids``, or the index into ``offsets``)
    z_m: np.ndarray  # (m,) float64 plane height
    center: np.ndarray  # (m, 2) float64 world x, y
    radius_m: np.ndarray  # (m,) float64
    inliers: np.ndarray  # (m,) int64 inlier counts among all points of the plane
    ok: np.ndarray  # (m,) bool: enough inliers (kept), else dropped and reported

    def __len__(self) -> int:
        return int(self.plane.shape[0])


def fit_circles(
    xy: np.ndarray,
    offsets: np.ndarray,
    z_m: np.ndarray,
    *,
    band_m: float = 0.10,
    iterations: int = 256,
    sample_cap: int = 4096,
    min_inliers: int = 50,
    min_inlier_fraction: float = 0.3,
    seed: int = 0,
    plane_ids: np.ndarray | None = None,
    sector_window_m: float = 1.0,
    origin: tuple[float, float] = (0.0, 0.0),
) -> CircleFits:
    """Fit one circle per plane to section points stored CSR by plane.

    Parameters
    ----------
    xy : ndarray, shape (n, 2) or (n, 3)
        Section points, float64 or float32, metres from ``origin``; only the first two columns
        (x, y) are used. Plane ``i`` holds rows ``offsets[i]:offsets[i + 1]``.
    offsets : ndarray, shape (m + 1,)
        Non-decreasing row offsets into ``xy`` (need not start at 0).
    z_m : ndarray, shape (m,)
        Height of each plane, metres (passed through to the result).
    band_m : float
        RANSAC and refinement inlier band: ``| |p - c| - r | <= band_m``, metres.
    iterations : int
        RANSAC hypotheses per plane.
    sample_cap : int
        At most this many points of a plane score the hypotheses.
    min_inliers, min_inlier_fraction : int, float
        A plane is ``ok`` when its final inlier count is at least ``min_inliers`` and at least
        ``min_inlier_fraction`` of its points.
    seed : int
        Non-negative seed; with the plane id it seeds each plane's random stream.
    plane_ids : ndarray of int, shape (m,), optional
        Global ids of the planes (default ``arange(m)``); they seed the random streams and are
        returned as ``CircleFits.plane``.
    origin : (float, float)
        World x, y of the points' origin, added to the centres (each plane is fitted relative
        to its mean point, in float64).

    Returns
    -------
    CircleFits
        One row per plane, including planes that failed (``ok`` False, NaN when no circle).

    Raises
    ------
    ValueError
        On inconsistent shapes, offsets out of range or invalid parameters.
    """
    xy = np.asarray(xy)
    if xy.dtype not in (np.float32, np.float64):
        xy = xy.astype(np.float64)
    xy = np.ascontiguousarray(xy)
    offsets = np.asarray(offsets)
    z_m = np.asarray(z_m, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] < 2:
        raise ValueError(f"xy must have shape (n, 2) or (n, 3), got {xy.shape}")
    if offsets.ndim != 1 or offsets.shape[0] < 1 or not np.issubdtype(offsets.dtype, np.integer):
        raise ValueError(f"offsets must be a 1-D integer array of planes + 1 entries, got "
                         f"shape {offsets.shape} dtype {offsets.dtype}")
    offsets = offsets.astype(np.int64, copy=False)
    m = offsets.shape[0] - 1
    if m > 0 and (offsets[0] < 0 or offsets[-1] > xy.shape[0] or np.any(np.diff(offsets) < 0)):
        raise ValueError(f"offsets must be non-decreasing within [0, {xy.shape[0]}], got "
                         f"[{offsets[0]} .. {offsets[-1]}]")
    if z_m.shape != (m,):
        raise ValueError(f"z_m must have shape ({m},) (one height per plane), got {z_m.shape}")
    if plane_ids is None:
        ids = np.arange(m, dtype=np.int64)
    else:
        ids = np.asarray(plane_ids)
        if ids.shape != (m,) or not np.issubdtype(ids.dtype, np.integer):
            raise ValueError(f"plane_ids must be {m} integers, got shape {ids.shape} "
                             f"dtype {ids.dtype}")
        ids = ids.astype(np.int64)
    if not (np.isfinite(band_m) and band_m > 0):
        raise ValueError(f"band_m must be a positive number of metres, got {band_m!r}")
    if iterations < 1 or sample_cap < 3:
        raise ValueError(f"need iterations >= 1 and sample_cap >= 3, got {iterations}, "
                         f"{sample_cap}")
    if not 0 <= seed < 2**64:
        raise ValueError(f"seed must be in [0, 2**64), got {seed}")

    center = np.full((m, 2), np.nan)
    radius = np.full(m, np.nan)
    inliers = np.zeros(m, dtype=np.int64)
    _fit_circles(xy, offsets, ids, np.uint64(seed), float(band_m), int(iterations),
                 int(sample_cap), center, radius, inliers, float(sector_window_m))
    center += np.asarray(origin, dtype=np.float64)
    counts = np.diff(offsets)
    ok = (np.isfinite(radius) & (inliers >= min_inliers)
          & (inliers >= min_inlier_fraction * counts))
    return CircleFits(ids, z_m.copy(), center, radius, inliers, ok)


@ngjit
def _splitmix64(state):  # pragma: no cover - compiled
    """One step of splitmix64: (new state, 64 random bits)."""
    state = state + _GOLDEN
    z = state
    z = (z ^ (z >> np.uint64(30))) * _MIX1
    z = (z ^ (z >> np.uint64(27))) * _MIX2
    return state, z ^ (z >> np.uint64(31))


@ngjit
def _plane_state(seed, plane_id):  # pragma: no cover - compiled
    """The initial random state of a plane, from the job seed and the global plane id."""
    _, a = _splitmix64(seed)
    return a ^ (np.uint64(plane_id) * _GOLDEN)


@ngjit
def _circle3(x0, y0, x1, y1, x2, y2):  # pragma: no cover - compiled
    """Circle through three points: (cx, cy, r, ok); ok False when (nearly) collinear."""
    ax = x1 - x0
    ay = y1 - y0
    bx = x2 - x0
    by = y2 - y0
    a2 = ax * ax + ay * ay
    b2 = bx * bx + by * by
    d = 2.0 * (ax * by - ay * bx)
    if not abs(d) > 1e-12 * (a2 + b2):
        return 0.0, 0.0, 0.0, False
    ux = (by * a2 - ay * b2) / d
    uy = (ax * b2 - bx * a2) / d
    return x0 + ux, y0 + uy, np.sqrt(ux * ux + uy * uy), True


@ngjit
def _solve3(a00, a01, a02, a11, a12, a22, b0, b1, b2):  # pragma: no cover - compiled
    """Solve a symmetric 3 x 3 system by Cramer's rule: (x0, x1, x2, ok)."""
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    det = a00 * c00 + a01 * c01 + a02 * c02
    scale = abs(a00 * a11 * a22) + abs(a01 * a01 * a22) + abs(a02 * a02 * a11) + 1e-300
    if not abs(det) > 1e-14 * scale:
        return 0.0, 0.0, 0.0, False
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    x0 = (c00 * b0 + c01 * b1 + c02 * b2) / det
    x1 = (c01 * b0 + c11 * b1 + c12 * b2) / det
    x2 = (c02 * b0 + c12 * b1 + c22 * b2) / det
    return x0, x1, x2, True


@ngjit
def _count_inliers(x, y, cx, cy, r, band):  # pragma: no cover - compiled
    """Points with | |p - c| - r | <= band (compared as squared distances)."""
    lo = r - band
    lo2 = lo * lo if lo > 0.0 else 0.0
    hi2 = (r + band) * (r + band)
    count = 0
    for j in range(x.shape[0]):
        dx = x[j] - cx
        dy = y[j] - cy
        d2 = dx * dx + dy * dy
        if d2 >= lo2 and d2 <= hi2:
            count += 1
    return count


@ngjit
def _select(x, y, cx, cy, r, band, ix, iy):  # pragma: no cover - compiled
    """Copy the inliers of circle (cx, cy, r) into ``ix, iy``; return their count."""
    lo = r - band
    lo2 = lo * lo if lo > 0.0 else 0.0
    hi2 = (r + band) * (r + band)
    n = 0
    for j in range(x.shape[0]):
        dx = x[j] - cx
        dy = y[j] - cy
        d2 = dx * dx + dy * dy
        if d2 >= lo2 and d2 <= hi2:
            ix[n] = x[j]
            iy[n] = y[j]
            n += 1
    return n


@ngjit
def _kasa(x, y):  # pragma: no cover - compiled
    """Algebraic (Kasa) circle fit to all of ``x, y``: (cx, cy, r, ok)."""
    n = x.shape[0]
    if n < 3:
        return 0.0, 0.0, 0.0, False
    mx = 0.0
    my = 0.0
    for j in range(n):
        mx += x[j]
        my += y[j]
    mx /= n
    my /= n
    sxx = 0.0
    sxy = 0.0
    syy = 0.0
    sx = 0.0
    sy = 0.0
    sxq = 0.0
    syq = 0.0
    sq = 0.0
    for j in range(n):
        u = x[j] - mx
        v = y[j] - my
        q = u * u + v * v
        sxx += u * u
        sxy += u * v
        syy += v * v
        sx += u
        sy += v
        sxq += u * q
        syq += v * q
        sq += q
    # minimise sum (q + D u + E v + F)^2
    d, e, f, ok = _solve3(sxx, sxy, sx, syy, sy, float(n), -sxq, -syq, -sq)
    if not ok:
        return 0.0, 0.0, 0.0, False
    ux = -0.5 * d
    uy = -0.5 * e
    r2 = ux * ux + uy * uy - f
    if not r2 > 0.0:
        return 0.0, 0.0, 0.0, False
    return mx + ux, my + uy, np.sqrt(r2), True


@ngjit_ieee
def _gauss_newton_terms(x, y, cx, cy, r, jx, jy, res):  # pragma: no cover - compiled
    """Each point's Jacobian row (jx, jy, -1) and residual about (cx, cy, r); a point at the
    centre gives zeros (it adds nothing to the sums). No branch and IEEE division: LLVM
    vectorises it."""
    for j in range(x.shape[0]):
        dx = x[j] - cx
        dy = y[j] - cy
        dd = np.sqrt(dx * dx + dy * dy)
        off = dd != 0.0
        jx[j] = -dx / dd if off else 0.0
        jy[j] = -dy / dd if off else 0.0
        res[j] = dd - r if off else 0.0


@ngjit
def _geometric(x, y, cx, cy, r, jx, jy, res):  # pragma: no cover - compiled
    """Gauss-Newton geometric circle fit to all of ``x, y``, started from (cx, cy, r);
    ``jx, jy, res`` (at least ``x.size``) are scratch.

    Each iteration takes the points' terms in a vectorised pass, then sums the normal
    equations in point order (the same sums, bit for bit, as one loop over the points; the
    order of a sum is never left to the compiler, so every CPU gives the same circle)."""
    n = x.shape[0]
    if n < 3:
        return cx, cy, r, False
    for _ in range(_GN_ITERATIONS):
        _gauss_newton_terms(x, y, cx, cy, r, jx[:n], jy[:n], res[:n])
        a00 = 0.0
        a01 = 0.0
        a02 = 0.0
        a11 = 0.0
        a12 = 0.0
        b0 = 0.0
        b1 = 0.0
        b2 = 0.0
        for j in range(n):
            ux = jx[j]
            uy = jy[j]
            e = res[j]
            a00 += ux * ux
            a01 += ux * uy
            a02 -= ux
            a11 += uy * uy
            a12 -= uy
            b0 -= ux * e
            b1 -= uy * e
            b2 += e
        # the Jacobian's third column is -1, so (J^T J)[2, 2] = n
        dcx, dcy, dr, ok = _solve3(a00, a01, a02, a11, a12, float(n), b0, b1, b2)
        if not ok:
            return cx, cy, r, False
        cx += dcx
        cy += dcy
        r += dr
        if abs(dcx) + abs(dcy) + abs(dr) <= 1e-10 * (abs(r) + 1.0):
            break
    return cx, cy, r, r > 0.0


@ngjit
def _needed_iterations(best, m, iterations):  # pragma: no cover - compiled
    """Hypotheses enough to have drawn, with probability ``1 - _MISS``, one sample of three
    inliers of a circle with ``best`` of the ``m`` points (at least ``_MIN_ITERATIONS``, at
    most ``iterations``)."""
    w = best / m
    good = w * w * w
    if good >= 1.0:
        need = _MIN_ITERATIONS
    elif good <= 0.0:
        need = iterations
    else:
        need = int(np.ceil(np.log(_MISS) / np.log(1.0 - good)))
    return min(max(need, _MIN_ITERATIONS), iterations)


@ngjit
def _fit_plane(x, y, sx, sy, ix, iy, gx, gy, gr, plane_id, seed, band, iterations,
               sample_cap):  # pragma: no cover - compiled
    """RANSAC then refinement of one plane; (cx, cy, r, inliers) in the coordinates of x, y.

    ``sx, sy`` (at least ``min(n, sample_cap)`` entries) and ``ix, iy, gx, gy, gr`` (``n``)
    are scratch."""
    n = x.shape[0]
    if n < 3:
        return np.nan, np.nan, np.nan, 0
    m = min(n, sample_cap)
    for j in range(m):
        k = (j * n) // m
        sx[j] = x[k]
        sy[j] = y[k]
    subx = sx[:m]
    suby = sy[:m]
    state = _plane_state(seed, plane_id)
    um = np.uint64(m)
    best = -1
    bcx = np.nan
    bcy = np.nan
    br = np.nan
    need = iterations
    it = 0
    while it < need:
        it += 1
        state, a = _splitmix64(state)
        state, b = _splitmix64(state)
        state, c = _splitmix64(state)
        i0 = np.int64(a % um)
        i1 = np.int64(b % um)
        i2 = np.int64(c % um)
        if i0 == i1 or i0 == i2 or i1 == i2:
            continue
        cx, cy, r, ok = _circle3(subx[i0], suby[i0], subx[i1], suby[i1], subx[i2], suby[i2])
        if not ok:
            continue
        count = _count_inliers(subx, suby, cx, cy, r, band)
        if count > best:
            best = count
            bcx = cx
            bcy = cy
            br = r
            need = _needed_iterations(best, m, iterations)
    if best < 3:
        return np.nan, np.nan, np.nan, 0
    # refinement on all points: Kasa, then geometric fits until the inlier set settles
    count = _select(x, y, bcx, bcy, br, band, ix, iy)
    cx, cy, r, ok = _kasa(ix[:count], iy[:count])
    if not ok:
        cx, cy, r = bcx, bcy, br
    count = _select(x, y, cx, cy, r, band, ix, iy)
    for _ in range(_REFINE_ROUNDS):
        ncx, ncy, nr, ok = _geometric(ix[:count], iy[:count], cx, cy, r, gx, gy, gr)
        if not ok:
            break
        cx, cy, r = ncx, ncy, nr
        ncount = _select(x, y, cx, cy, r, band, ix, iy)
        if ncount == count:
            break
        count = ncount
    return cx, cy, r, count


_SECTORS = 36
_SECTOR_ROUNDS = 6
#: a sector holding fewer wall points than this fraction of the median sector's is dropped
_SPARSE_SECTOR = 0.25
#: points of a plane the sector refinement uses at most (every k-th): ~110 a sector for its
#: median, enough that the plane centres' distance to the true axis does not grow, for half
#: the time of twice as many (the circles tasks' time: ``benchmarks/bench_profile.py``)
_SECTOR_POINTS = 4096


#: tangents of the sector borders inside a quadrant (the sectors are 10 degrees; 9 a quadrant)
_SECTOR_TANS = np.tan(np.arange(1, _SECTORS // 4) * (2.0 * np.pi / _SECTORS))


@ngjit
def _sector_of(dx, dy, tans):  # pragma: no cover - compiled
    """Sector (0 .. _SECTORS - 1) of direction (dx, dy): ``floor((atan2(dy, dx) + pi) /
    width)``, from the quadrant of (-dx, -dy) and the border tangents inside it (no
    trigonometry: atan2 was most of the sector refinement's time). A point within rounding of
    a border may fall on either side of it, as with atan2."""
    u = -dx
    v = -dy
    if u > 0.0 and v >= 0.0:
        q = 0
        a, b = u, v
    elif u <= 0.0 and v > 0.0:
        q = 1
        a, b = v, -u
    elif u < 0.0 and v <= 0.0:
        q = 2
        a, b = -u, -v
    else:
        q = 3
        a, b = -v, u
    k = 0
    for t in tans:
        if b >= a * t:
            k += 1
        else:
            break
    return q * tans.shape[0] + q + k


@ngjit
def _sector_refine(x, y, cx, cy, r, window, outer, scratch):  # pragma: no cover - compiled
    """One sector-median refinement of a circle (module docstring, step 3)."""
    n = x.shape[0]
    # one pass takes each point's radius, sector and unit direction once (the trigonometry
    # was most of the circle fits' time); a second groups the window's points by sector
    sec = np.full(n, -1, dtype=np.int64)
    dist = np.empty(n)
    ux = np.empty(n)
    uy = np.empty(n)
    counts = np.zeros(_SECTORS, dtype=np.int64)
    tans = _SECTOR_TANS
    for j in range(n):
        dx = x[j] - cx
        dy = y[j] - cy
        d = np.sqrt(dx * dx + dy * dy)
        if abs(d - r) <= window and d > 0.0:
            k = _sector_of(dx, dy, tans)
            sec[j] = k
            counts[k] += 1
            dist[j] = d
            ux[j] = dx / d
            uy[j] = dy / d
    starts = np.zeros(_SECTORS + 1, dtype=np.int64)
    for k in range(_SECTORS):
        starts[k + 1] = starts[k] + counts[k]
    fill = starts[:-1].copy()
    gx = np.empty(n)
    gy = np.empty(n)
    for j in range(n):
        k = sec[j]
        if k >= 0:
            q = fill[k]
            scratch[q] = dist[j]
            gx[q] = ux[j]
            gy[q] = uy[j]
            fill[k] = q + 1
    px = np.empty(_SECTORS)
    py = np.empty(_SECTORS)
    wall_points = np.empty(_SECTORS)
    m = 0
    for k in range(_SECTORS):
        a, b = starts[k], starts[k + 1]
        if b - a < 3:
            continue
        # the wall is the outermost *dense* surface: histogram the sector's radii in bins of
        # ``outer``, take the outermost bin holding at least 30 % of the fullest bin's points
        # (sparse junk beyond the wall and inner structures in front of it are passed over)
        nb = max(1, int(2.0 * window / outer) + 1)
        hist = np.zeros(nb, dtype=np.int64)
        lo = r - window
        for j in range(a, b):
            q = min(max(int((scratch[j] - lo) / outer), 0), nb - 1)
            hist[q] += 1
        top = hist.max()
        q_wall = 0
        for q in range(nb - 1, -1, -1):
            if hist[q] >= 0.3 * top:
                q_wall = q
                break
        r_lo = lo + (q_wall - 1) * outer
        r_hi = lo + (q_wall + 2) * outer
        nk = 0
        for j in range(a, b):
            if r_lo <= scratch[j] <= r_hi:
                scratch[a + nk] = scratch[j]
                gx[a + nk] = gx[j]
                gy[a + nk] = gy[j]
                nk += 1
        b = a + nk
        if nk < 3:
            continue
        rm = np.median(scratch[a:b])
        # mean angle on the circle: the direction of the summed unit vectors
        sa = 0.0
        ca = 0.0
        for j in range(a, b):
            sa += gy[j]
            ca += gx[j]
        phi = np.arctan2(sa, ca)
        px[m] = cx + rm * np.cos(phi)
        py[m] = cy + rm * np.sin(phi)
        wall_points[m] = nk
        m += 1
    # a sector whose wall bin holds a few points (junk where the wall was not seen) is no
    # wall: it must hold a quarter of the typical sector's points
    if m > 0:
        least = _SPARSE_SECTOR * np.median(wall_points[:m])
        dense = 0
        for k in range(m):
            if wall_points[k] >= least:
                px[dense] = px[k]
                py[dense] = py[k]
                dense += 1
        m = dense
    if m < 8:
        return cx, cy, r
    ncx, ncy, nr, ok = _kasa(px[:m], py[:m])
    if not ok:
        return cx, cy, r
    res = np.empty(m)
    for k in range(m):
        res[k] = abs(np.sqrt((px[k] - ncx) ** 2 + (py[k] - ncy) ** 2) - nr)
    mad = np.median(res)
    keep = 0
    for k in range(m):
        if res[k] <= 3.0 * 1.4826 * mad + 1e-9:
            px[keep] = px[k]
            py[keep] = py[k]
            keep += 1
    if keep >= 8 and keep < m:
        ncx2, ncy2, nr2, ok2 = _kasa(px[:keep], py[:keep])
        if ok2:
            return ncx2, ncy2, nr2
    return ncx, ncy, nr


@ngjit
def _fit_circles(xy, offsets, plane_ids, seed, band, iterations, sample_cap,
                 center, radius, inliers, window):  # pragma: no cover - compiled
    """Fit every plane of a CSR set of points into ``center``, ``radius``, ``inliers``."""
    nplanes = offsets.shape[0] - 1
    largest = 3
    for i in range(nplanes):
        largest = max(largest, offsets[i + 1] - offsets[i])
    # scratch buffers shared by all planes of the call
    x = np.empty(largest)
    y = np.empty(largest)
    ix = np.empty(largest)
    iy = np.empty(largest)
    gx = np.empty(largest)
    gy = np.empty(largest)
    gr = np.empty(largest)
    sx = np.empty(min(largest, sample_cap))
    sy = np.empty(min(largest, sample_cap))
    for i in range(nplanes):
        a = offsets[i]
        n = offsets[i + 1] - a
        if n < 3:
            continue
        # work relative to the plane's mean point: world coordinates may be large
        mx = 0.0
        my = 0.0
        for j in range(n):
            mx += xy[a + j, 0]
            my += xy[a + j, 1]
        mx /= n
        my /= n
        for j in range(n):
            x[j] = xy[a + j, 0] - mx
            y[j] = xy[a + j, 1] - my
        cx, cy, r, count = _fit_plane(x[:n], y[:n], sx, sy, ix, iy, gx, gy, gr, plane_ids[i],
                                      seed, band, iterations, sample_cap)
        if count > 0 and window > 0:
            # a deterministic subsample is plenty for 36 sector medians
            step = max(1, n // _SECTOR_POINTS)
            m = 0
            for j in range(0, n, step):
                x[m] = x[j]
                y[m] = y[j]
                m += 1
            for _ in range(_SECTOR_ROUNDS):
                ncx, ncy, nr = _sector_refine(x[:m], y[:m], cx, cy, r, window, band, ix)
                moved = abs(ncx - cx) + abs(ncy - cy) + abs(nr - r)
                cx, cy, r = ncx, ncy, nr
                if moved < 1e-5:
                    break
        if count > 0:
            center[i, 0] = cx + mx
            center[i, 1] = cy + my
            radius[i] = r
            inliers[i] = count
