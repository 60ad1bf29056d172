"""Segmentation of the radius profile R(z) into cylinders, cones and tori (paper section 2.2).

The input is one robust radius per plane about the fitted axis (metres) at the plane heights
``z_m``; the output is a contiguous list of :class:`furnace_wall.tasks.profile.Segment` from the lowest to the
highest plane, each with its initial parameters (paper Table 1: S1 cylinder, S2 cone, ...).

Why not a plain dynamic programme with a penalty per segment: the penalty that keeps a smooth
as-built distortion of a few centimetres over metres in one cylinder (a sum of squares of the
order of the distortion squared times the planes) also lets a 10 cm deterioration bump or a short
cone through, because the three cost the same in squared residuals. What tells them apart is
shape: a design border is *sharp* (a kink within one plane, or the onset of a fillet of ~1 m
radius), a distortion is smooth, and a bump returns to the wall it left. So the borders are found
by a local test and the pieces cleaned up by rules, in order (``tol`` is ``tolerance_m``, ``W``
is ``window_m``):

1. **Clean.** Non-finite radii are dropped and the planes sorted by height. The local noise
   ``sigma(z)`` is the running median (over +-2 m) of normalised third divided differences of R
   (which a kink or a fillet's curvature hardly moves); every fit is weighted by
   ``1 / sigma^2``, so sparse noisy planes near the top count less. A *spike* (a plane farther
   than ``max(6 sigma, 3 tol)`` from the robust lines through its 4 nearest neighbours on each
   side, three times that where there is one side; e.g. a circle fitted to an inner structure)
   is ignored; a step in the wall agrees with one side and stays.
2. **Breaks.** At every border between two planes, one line is fitted to the planes within
   ``W`` below and above, and one line to each side. The border is a *break candidate* when the
   single line misfits by more than ``tol`` (RMS of the extra residual over the window) and
   significantly (a weighted chi-square increase of at least ``significance``). A kink of slope
   change ``ds`` scores ``0.14 ds W``; a smooth distortion of curvature ``kappa`` only
   ``0.15 kappa W^2`` (a sine of 0.5 m amplitude and 6.6 m wavelength: under 2 cm). Breaks are the
   local maxima of the score, at least ``min_length_m`` apart. A break next to a piece that bends
   away smoothly moves to the tangent point of the best line + tangent arc (the score peaks
   inside a fillet, not at its onset).
3. **Pieces** between breaks are cleaned up until nothing changes:

   - *bumps*: a run of pieces no longer than ``max_bump_m`` whose outer neighbours continue each
     other (the planes within ``2 W`` either side of the run pass the break test as one line) is
     local deterioration: it joins its neighbours, and its planes are ignored by the fits when
     they depart from that line by more than ``tol / 2`` RMS;
   - *short pieces* (under ``min_length_m`` or 4 usable planes) join the neighbour they fit best;
   - *borders move* within ``W``: between straight pieces to the best kink of two lines fitted
     within ``3 W`` (local lines follow the wall where distortion moves it from the pieces' mean
     models), between a torus and a straight piece to the tangent point of a joint fit;
   - each piece is *classified*. A **torus** when (a) a circular arc in the (z, r) half-plane
     fits it much better than a line (at most half the weighted residual, an RMS gain of at least
     ``tol / 2``, a chi-square gain of ``significance``) and not significantly worse than a
     broken line, or (b) it bends away from a straight neighbour: a line plus an arc tangent to it
     fits the neighbour's ``2 W`` and the piece at least as well as a continuous broken line (to
     within a chi-square of ``_KINK_PARAM_CHI2``). Either way the wall must turn by at least
     ``min_turn_rad`` along it. Otherwise a **cylinder** when the line's ``|dR/dz|`` is at most
     ``cylinder_slope``, else a **cone**;
   - neighbours *merge* (the best pair first) when one model of the union fits nearly as well as
     the two (RMS excess at most ``tol / 2``, or a chi-square excess under ``significance``); two
     straight pieces also when their border fails the break test or when both are cylinders
     whose radii differ by at most ``tol``.

4. **Borders.** Between two straight pieces the border is the intersection of their local lines,
   kept between the planes either side; between a torus and a straight piece, the tangent point
   of their joint fit (for a cylinder, the torus centre height) unless tangency fits
   significantly worse (a corner: then half-way between the planes, as for any other pair).

Initial parameters: a cylinder's radius is the weighted mean of its radii (paper: "the average of
circle radii"); a cone's ``radius_bottom`` / ``radius_top`` are its line at ``z_min`` /
``z_max``; a torus's ``center_z``, ``center_r``, ``tube_radius`` and ``sign`` come from its
(tangent) arc.

Limits: the decision torus or cone is statistical; a fillet of ~0.4 m with a handful of planes at
~1 cm noise is sometimes taken for a cone (about 3 profiles in 100 of the tests' generator at
half scale), and the onset of a tangent fillet is found to a few centimetres, less well when the
as-built distortion bends the wall near it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from furnace_wall.tasks._jit import ngjit
from furnace_wall.tasks.kinds import SegmentKind
from furnace_wall.tasks.profile import Segment

__all__ = ["segment_profile"]

_MIN_PLANES = 4  # usable planes a piece needs for a line (and an arc) fit
_NOISE_WINDOW_M = 2.0  # half-width of the running median giving the local noise
_SIGMA_FLOOR_M = 5e-4  # the local noise is never taken below this
_SPIKE_NEIGHBOURS = 4  # planes each side whose line a spike disagrees with
_MAX_ROUNDS = 30
#: chi-square worth of the one parameter a kink (two free lines) has more than a line and a
#: tangent arc: a smooth bend is preferred unless the kink fits better by more than this
_KINK_PARAM_CHI2 = 2.0
#: the straight neighbour of a torus is fitted over this many windows next to it
_LINE_SIDE_WINDOWS = 2.0


@dataclass(frozen=True, slots=True)
class _Params:
    tol: float
    min_length: float
    window: float
    max_bump: float
    cylinder_slope: float
    min_turn: float
    significance: float


@dataclass(frozen=True, slots=True)
class _Fit:
    """A model fitted to one piece: ``kind`` in {"const", "line", "arc"} and its coefficients."""

    kind: str
    coef: tuple[float, ...]  # const (R,), line (c0, c1) with R = c0 + c1 z, arc (zc, rc, a, sign)
    sse_w: float  # sum w e^2 (chi-square) over the usable planes
    sse_u: float  # sum e^2 (metres^2)
    n: int  # usable planes


def segment_profile(
    z_m: np.ndarray,
    radius_m: np.ndarray,
    *,
    tolerance_m: float = 0.02,
    min_length_m: float = 0.3,
    window_m: float = 0.5,
    max_bump_m: float = 1.5,
    cylinder_slope: float = 0.05,
    min_turn_rad: float = 0.3,
    significance: float = 25.0,
) -> list[Segment]:
    """Split a radius profile R(z) into cylinders, cones and tori (paper Table 1).

    The rule is in the module docstring; it is robust to noise, missing planes (gaps), smooth
    as-built distortion of a few centimetres, local deterioration bumps over 0.3 to
    ``max_bump_m`` of height and isolated wild radii.

    Parameters
    ----------
    z_m : ndarray, shape (k,)
        Plane heights along the axis, metres (any order; planes may be missing).
    radius_m : ndarray, shape (k,)
        The robust radius of each plane about the axis, metres; NaN for a plane without one.
    tolerance_m : float
        Deviation scale, metres: a break must change the local fit by more than this (RMS),
        neighbours merge when one model fits within half of it, cylinders within it.
    min_length_m : float
        Shortest segment, metres (also the least distance between breaks).
    window_m : float
        Height either side of a border that decides whether it is a break, metres; also how far a
        border moves in one refinement step.
    max_bump_m : float
        Longest local deviation (deterioration) that is absorbed by its neighbours, metres.
    cylinder_slope : float
        Largest ``|dR/dz|`` (unitless) of a cylinder; steeper straight pieces are cones.
    min_turn_rad : float
        Least change of the wall's direction along a torus, radians.
    significance : float
        Chi-square (against the local noise) a break, a merge refusal or a torus must exceed.

    Returns
    -------
    list of Segment
        Bottom to top; segment k's ``z_max`` equals segment k+1's ``z_min``; the first starts at
        the lowest usable plane and the last ends at the highest.

    Raises
    ------
    ValueError
        On shapes that differ, bad parameters, or fewer than 4 usable planes spanning
        ``min_length_m``.
    """
    z = np.asarray(z_m, dtype=np.float64)
    r = np.asarray(radius_m, dtype=np.float64)
    if z.ndim != 1 or z.shape != r.shape:
        raise ValueError(f"z_m and radius_m must be 1-D of equal length, got {z.shape} and "
                         f"{r.shape}")
    for name, value in (("tolerance_m", tolerance_m), ("min_length_m", min_length_m),
                        ("window_m", window_m), ("max_bump_m", max_bump_m),
                        ("min_turn_rad", min_turn_rad), ("significance", significance)):
        if not (np.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be positive, got {value!r}")
    if not (np.isfinite(cylinder_slope) and cylinder_slope >= 0):
        raise ValueError(f"cylinder_slope must be >= 0, got {cylinder_slope!r}")
    prm = _Params(float(tolerance_m), float(min_length_m), float(window_m), float(max_bump_m),
                  float(cylinder_slope), float(min_turn_rad), float(significance))

    keep = np.isfinite(z) & np.isfinite(r)
    z, inverse = np.unique(z[keep], return_inverse=True)  # sorted; repeated heights averaged
    r = np.bincount(inverse, weights=r[keep]) / np.bincount(inverse)
    if z.size < _MIN_PLANES or z[-1] - z[0] < prm.min_length:
        raise ValueError(f"segmenting a profile needs at least {_MIN_PLANES} planes with a radius "
                         f"spanning {prm.min_length} m, got {z.size} planes"
                         + (f" over {z[-1] - z[0]:.3f} m" if z.size else ""))
    sigma = _local_noise(z, r)
    use = ~_spikes(z, r, sigma, prm.tol)
    if np.count_nonzero(use) < _MIN_PLANES:
        use[:] = True
    w = 1.0 / sigma**2

    seg = _Segmenter(z, r, w, use, prm)
    cuts = seg.detect_breaks()
    cuts = seg.settle(cuts)
    return seg.to_segments(cuts)


# --------------------------------------------------------------------------------------------
# cleaning


def _local_noise(z: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Per-plane noise standard deviation (metres): running medians of normalised third
    divided differences, which a quadratic trend (a kink, the curvature of a fillet) hardly
    affects."""
    n = z.size
    e = np.full(n, np.nan)
    if n >= 4:
        zs = np.stack([z[:-3], z[1:-2], z[2:-1], z[3:]])  # 4 consecutive planes
        rs = np.stack([r[:-3], r[1:-2], r[2:-1], r[3:]])
        c = np.ones_like(zs)
        for k in range(4):
            for m in range(4):
                if m != k:
                    c[k] /= zs[k] - zs[m]
        c /= np.sqrt((c * c).sum(axis=0))
        e[1:-2] = np.abs((c * rs).sum(axis=0))
    lo = np.searchsorted(z, z - _NOISE_WINDOW_M, "left")
    hi = np.searchsorted(z, z + _NOISE_WINDOW_M, "right")
    sigma = 1.4826 * _window_medians(e, lo, hi, 3)
    if not np.any(np.isfinite(sigma)):
        sigma[:] = _SIGMA_FLOOR_M
    else:
        fill = np.nanmedian(sigma)
        sigma = np.where(np.isfinite(sigma), sigma, fill)
    return np.maximum(sigma, _SIGMA_FLOOR_M)


@ngjit
def _window_medians(e, lo, hi, min_count):  # pragma: no cover - compiled
    """The median of the finite values of ``e[lo[i]:hi[i]]`` for every i; NaN where fewer
    than ``min_count`` (one numpy median a plane was a sixth of the segmentation's time)."""
    out = np.empty(lo.size)
    buf = np.empty(e.size)
    for i in range(lo.size):
        m = 0
        for j in range(lo[i], hi[i]):
            if np.isfinite(e[j]):
                buf[m] = e[j]
                m += 1
        if m < min_count:
            out[i] = np.nan
            continue
        for j in range(1, m):  # insertion sort: a window holds ~80 values
            v = buf[j]
            k = j - 1
            while k >= 0 and buf[k] > v:
                buf[k + 1] = buf[k]
                k -= 1
            buf[k + 1] = v
        h = m // 2
        out[i] = buf[h] if m % 2 else (buf[h - 1] + buf[h]) / 2
    return out


def _spikes(z: np.ndarray, r: np.ndarray, sigma: np.ndarray, tol: float) -> np.ndarray:
    """Planes whose radius departs from the (Theil-Sen) lines through their neighbours on both
    sides by more than ``max(6 sigma, 3 tol)``."""
    n = z.size
    bad = np.zeros(n, dtype=bool)
    limits = np.maximum(6.0 * sigma, 3.0 * tol)
    # cheap screen: the median of the linear interpolations between pairs of neighbours (one
    # below, one above, up to 3 planes away); only planes far from it (and the end planes) get
    # the robust test below
    preds = []
    for da in range(1, 4):
        for db in range(1, 4):
            p = np.full(n, np.nan)
            if n > da + db:
                i = np.arange(da, n - db)
                t = (z[i] - z[i - da]) / (z[i + db] - z[i - da])
                p[i] = (1 - t) * r[i - da] + t * r[i + db]
            preds.append(p)
    stack = np.stack(preds)
    some = np.any(np.isfinite(stack), axis=0)
    screen = np.full(n, np.nan)
    if np.any(some):
        screen[some] = np.nanmedian(stack[:, some], axis=0)
    check = ~(np.abs(r - screen) <= 0.5 * limits)
    check[:3] = True
    check[-3:] = True
    for i in np.flatnonzero(check):
        # a spike disagrees with the lines through its nearest neighbours on *both* sides (a
        # step in the wall agrees with one side); an end plane has one side, and 3 times the
        # limit for it
        sides = [side for side in (np.arange(max(0, i - _SPIKE_NEIGHBOURS), i),
                                   np.arange(i + 1, min(n, i + 1 + _SPIKE_NEIGHBOURS)))
                 if side.size >= 2]
        limit = limits[i] * (1.0 if len(sides) == 2 else 3.0)
        bad[i] = bool(sides) and all(
            abs(r[i] - _theil_sen_at(z[side], r[side], z[i])) > limit for side in sides)
    return bad


def _theil_sen_at(u: np.ndarray, v: np.ndarray, at: float) -> float:
    """The Theil-Sen line through (u, v) (distinct u), evaluated at ``at``."""
    iu, ju = np.triu_indices(u.size, 1)
    slope = float(np.median((v[ju] - v[iu]) / (u[ju] - u[iu])))
    return float(np.median(v - slope * (u - at)))


# --------------------------------------------------------------------------------------------
# model fits on one piece (z, r, w with w = 0 for planes to ignore)


def _fit_const(z: np.ndarray, r: np.ndarray, w: np.ndarray) -> _Fit | None:
    sw = w.sum()
    if not sw > 0:
        return None
    c = float(w @ r / sw)
    e = r - c
    m = w > 0
    return _Fit("const", (c,), float(w @ (e * e)), float(e[m] @ e[m]), int(m.sum()))


def _fit_line(z: np.ndarray, r: np.ndarray, w: np.ndarray) -> _Fit | None:
    ok, c0, c1, sse_w, sse_u, n = _line_kernel(z, r, w)
    return _Fit("line", (c0, c1), sse_w, sse_u, n) if ok else None


@ngjit
def _line_kernel(z, r, w):  # pragma: no cover - compiled
    """Weighted least-squares line r = c0 + c1 z over the planes with w > 0 (needs two):
    (ok, c0, c1, sum w e^2, sum e^2 over w > 0, planes with w > 0). A numpy version's dozen
    small-array calls were most of the segmentation's time (~1 200 fits a furnace)."""
    sw = swz = swr = 0.0
    m = 0
    for i in range(z.size):
        sw += w[i]
        swz += w[i] * z[i]
        swr += w[i] * r[i]
        if w[i] > 0:
            m += 1
    if m < 2:
        return False, 0.0, 0.0, 0.0, 0.0, m
    zm = swz / sw
    rm = swr / sw
    szz = szr = 0.0
    for i in range(z.size):
        dz = z[i] - zm
        szz += w[i] * dz * dz
        szr += w[i] * dz * (r[i] - rm)
    if not szz > 0:
        return False, 0.0, 0.0, 0.0, 0.0, m
    c1 = szr / szz
    c0 = rm - c1 * zm
    sse_w = sse_u = 0.0
    for i in range(z.size):
        e = r[i] - (c0 + c1 * z[i])
        sse_w += w[i] * e * e
        if w[i] > 0:
            sse_u += e * e
    return True, c0, c1, sse_w, sse_u, m


def _arc_eval(coef: tuple[float, ...], z: np.ndarray) -> np.ndarray:
    zc, rc, a, sign = coef
    u = np.asarray(z) - zc
    return rc + sign * np.sqrt(np.maximum(a * a - u * u, 0.0))


def _arc_slope(coef: tuple[float, ...], z: np.ndarray | float) -> np.ndarray:
    zc, _, a, sign = coef
    u = np.asarray(z, dtype=np.float64) - zc
    return -sign * u / np.sqrt(np.maximum(a * a - u * u, 1e-300))


def _fit_arc(z: np.ndarray, r: np.ndarray, w: np.ndarray) -> _Fit | None:
    """Weighted circle fit in the (z, r) plane (Kasa then Gauss-Newton), r-residuals."""
    m = w > 0
    if np.count_nonzero(m) < _MIN_PLANES:
        return None
    zz, rr, ww = z[m], r[m], w[m]
    zm, rm = np.average(zz, weights=ww), np.average(rr, weights=ww)
    u, v = zz - zm, rr - rm
    q = u * u + v * v
    a_mat = np.stack([u, v, np.ones_like(u)], axis=1)
    sq = np.sqrt(ww)
    try:
        sol = np.linalg.lstsq(a_mat * sq[:, None], -q * sq, rcond=None)[0]
    except np.linalg.LinAlgError:
        return None
    cu, cv = -0.5 * sol[0], -0.5 * sol[1]
    rad2 = cu * cu + cv * cv - sol[2]
    if not (np.isfinite(rad2) and rad2 > 0):
        return None
    p = np.array([cu, cv, np.sqrt(rad2)])
    for _ in range(50):
        du, dv = u - p[0], v - p[1]
        d = np.hypot(du, dv)
        if np.any(d == 0):
            return None
        jac = np.stack([-du / d, -dv / d, -np.ones_like(d)], axis=1) * sq[:, None]
        res = (d - p[2]) * sq
        try:
            step = np.linalg.lstsq(jac, -res, rcond=None)[0]
        except np.linalg.LinAlgError:
            return None
        p = p + step
        if np.abs(step).sum() <= 1e-12 * (abs(p[2]) + 1.0):
            break
    zc, rc, a = float(p[0] + zm), float(p[1] + rm), float(abs(p[2]))
    if not (np.isfinite(a) and a > 0) or np.max(np.abs(zz - zc)) >= a:
        return None  # the arc does not cover the piece as a function r(z)
    sign = 1.0 if np.median(rr - rc) >= 0 else -1.0
    coef = (zc, rc, a, sign)
    e = r - _arc_eval(coef, z)
    return _Fit("arc", coef, float(w @ (e * e)), float(e[m] @ e[m]), int(m.sum()))


def _fit_kind(kind: str, z: np.ndarray, r: np.ndarray, w: np.ndarray) -> _Fit | None:
    if kind == "const":
        return _fit_const(z, r, w)
    if kind == "line":
        return _fit_line(z, r, w)
    return _fit_arc(z, r, w)


def _predict(fit: _Fit, z: np.ndarray | float) -> np.ndarray:
    z = np.asarray(z, dtype=np.float64)
    if fit.kind == "const":
        return np.full_like(z, fit.coef[0])
    if fit.kind == "line":
        return fit.coef[0] + fit.coef[1] * z
    return _arc_eval(fit.coef, z)


def _slope(fit: _Fit, z: float) -> float:
    if fit.kind == "const":
        return 0.0
    if fit.kind == "line":
        return fit.coef[1]
    return float(_arc_slope(fit.coef, z))


_KIND_OF_TYPE = {SegmentKind.CYLINDER: "const", SegmentKind.CONE: "line", SegmentKind.TORUS: "arc"}


# --------------------------------------------------------------------------------------------
# the segmentation on cleaned planes


class _Segmenter:
    """Pieces of the cleaned profile as cut indices ``[0, j1, ..., n]`` into the planes.

    Piece k holds planes ``cuts[k]:cuts[k + 1]``; ``use`` marks the planes the fits see."""

    def __init__(self, z: np.ndarray, r: np.ndarray, w: np.ndarray, use: np.ndarray,
                 prm: _Params) -> None:
        self.z = z
        self.r = r
        self.w0 = w
        self.use = use
        self.prm = prm
        self._w = np.where(use, w, 0.0)
        self._cache: dict[tuple, object] = {}
        self._zc = np.concatenate([[z[0]], 0.5 * (z[:-1] + z[1:]), [z[-1]]])

    def ignore(self, a: int, b: int) -> None:
        """Exclude planes [a, b) from every fit from now on."""
        self.use[a:b] = False
        self._w = np.where(self.use, self.w0, 0.0)
        self._cache.clear()

    @property
    def w(self) -> np.ndarray:
        return self._w

    def zcut(self, j: int) -> float:
        """Height of cut j: half-way between planes j-1 and j (the ends at the end planes)."""
        return float(self._zc[j])

    def extent(self, a: int, b: int) -> float:
        return self.zcut(b) - self.zcut(a)

    def usable(self, a: int, b: int) -> int:
        return int(np.count_nonzero(self.use[a:b]))

    def below(self, zb: float, lo: int) -> int:
        """First plane index >= lo with z >= zb."""
        return max(lo, int(np.searchsorted(self.z, zb, "left")))

    def above(self, zb: float, hi: int) -> int:
        """One past the last plane index < hi with z <= zb."""
        return min(hi, int(np.searchsorted(self.z, zb, "right")))

    # ---- fits -----------------------------------------------------------------------------

    def fit(self, a: int, b: int, kind: str) -> _Fit | None:
        key = ("fit", a, b, kind)
        if key not in self._cache:
            self._cache[key] = _fit_kind(kind, self.z[a:b], self.r[a:b], self.w[a:b])
        return self._cache[key]  # type: ignore[return-value]

    def split_stats(self, lo: int, j: int, hi: int) -> tuple[float, float]:
        """(RMS excess in metres, chi-square excess) of one line over planes [lo, hi) against
        one line over [lo, j) and one over [j, hi)."""
        fl, fr, fb = self.fit(lo, j, "line"), self.fit(j, hi, "line"), self.fit(lo, hi, "line")
        if fl is None or fr is None or fb is None:
            return 0.0, 0.0
        excess_u = max(fb.sse_u - fl.sse_u - fr.sse_u, 0.0)
        excess_w = max(fb.sse_w - fl.sse_w - fr.sse_w, 0.0)
        return float(np.sqrt(excess_u / fb.n)), float(excess_w)

    def break_score(self, a: int, j: int, b: int) -> float:
        """The break statistic of cut j using planes in [a, b): the RMS excess of one line over
        the planes within ``W`` either side (in units of ``tol``), 0 unless significant."""
        prm = self.prm
        zb = self.zcut(j)
        lo, hi = self.below(zb - prm.window, a), self.above(zb + prm.window, b)
        if self.usable(lo, j) < _MIN_PLANES or self.usable(j, hi) < _MIN_PLANES:
            return 0.0
        d, chi = self.split_stats(lo, j, hi)
        return d / prm.tol if chi >= prm.significance else 0.0

    def is_break(self, a: int, j: int, b: int) -> bool:
        """Whether cut j (between pieces [a, j) and [j, b)) passes the break test of step 2."""
        zb = self.zcut(j)
        lo, hi = self.below(zb - self.prm.window, a), self.above(zb + self.prm.window, b)
        if self.usable(lo, j) < _MIN_PLANES or self.usable(j, hi) < _MIN_PLANES:
            return True  # cannot tell: keep the border
        return self.break_score(a, j, b) >= 1.0

    def detect_breaks(self) -> list[int]:
        prm = self.prm
        n = self.z.size
        score = np.zeros(n + 1)
        for j in range(1, n):
            sc = self.break_score(0, j, n)
            if sc >= 1.0:
                score[j] = sc
        self._cache.clear()
        # local maxima of the statistic within min_length, kept at least min_length apart
        cuts: list[int] = []
        for j in np.argsort(-score, kind="stable"):
            if score[j] <= 0:
                break
            near = np.abs(self._zc - self._zc[j]) <= prm.min_length
            if score[j] < score[near].max():
                continue
            if all(abs(self._zc[j] - self._zc[c]) >= prm.min_length for c in cuts):
                cuts.append(int(j))
        return [0, *sorted(cuts), n]

    # ---- classification -----------------------------------------------------------------

    def piece(self, cuts: list[int], k: int) -> tuple[str, _Fit] | None:
        """The type and model of piece k of ``cuts`` (its neighbours give the context)."""
        lo = cuts[k - 1] if k > 0 else None
        hi = cuts[k + 2] if k + 2 < len(cuts) else None
        return self.classify(cuts[k], cuts[k + 1], lo, hi)

    def classify(self, a: int, b: int, lo: int | None = None,
                 hi: int | None = None) -> tuple[str, _Fit] | None:
        """The segment type of planes [a, b) and its model fit (None when not fittable).

        ``lo`` / ``hi`` are the first plane of the piece below / one past the last plane of the
        piece above, when there are such neighbours: a piece that bends smoothly away from a
        straight neighbour (a tangent arc fits the pair better than a kink) is a torus."""
        key = ("cls", a, b, lo, hi)
        if key in self._cache:
            return self._cache[key]  # type: ignore[return-value]
        out = self._classify(a, b, lo, hi)
        self._cache[key] = out
        return out

    def _classify(self, a: int, b: int, lo: int | None,
                  hi: int | None) -> tuple[str, _Fit] | None:
        prm = self.prm
        line = self.fit(a, b, "line")
        if line is None:
            const = self.fit(a, b, "const")
            return None if const is None else (SegmentKind.CYLINDER, const)
        arc = self.fit(a, b, "arc")
        if arc is not None and self._is_torus(line, arc, a, b):
            return SegmentKind.TORUS, arc
        sign = self._bends(a, b, line)
        if sign != 0.0:
            best = None
            for arc_above, other in ((True, lo), (False, hi)):
                if other is None:
                    continue
                got = self.tangent_vs_kink(a, b, other, arc_above, sign)
                if (got is not None and got[0] >= -_KINK_PARAM_CHI2
                        and (best is None or got[0] > best[0])):
                    best = got
            if best is not None:
                coef = best[1]
                zz = self.z[a:b]
                e = self.r[a:b] - _arc_eval(coef, zz)
                m = self.w[a:b] > 0
                fit = _Fit("arc", coef, float(self.w[a:b] @ (e * e)), float(e[m] @ e[m]),
                           int(m.sum()))
                return SegmentKind.TORUS, fit
        if abs(line.coef[1]) <= prm.cylinder_slope:
            const = self.fit(a, b, "const")
            assert const is not None
            return SegmentKind.CYLINDER, const
        return SegmentKind.CONE, line

    def _is_torus(self, line: _Fit, arc: _Fit, a: int, b: int) -> bool:
        """Piece-local torus test: the arc fits much better than a line or a broken line."""
        prm = self.prm
        if self._turn(arc.coef, a, b) < prm.min_turn:
            return False
        gain_u = max(line.sse_u - arc.sse_u, 0.0)
        if not (arc.sse_w <= 0.5 * line.sse_w and np.sqrt(gain_u / arc.n) >= 0.5 * prm.tol
                and line.sse_w - arc.sse_w >= prm.significance):
            return False
        # a kink (two lines) is not a torus: the arc must not be significantly worse than the
        # best broken line, which has one parameter more
        return bool(arc.sse_w - self._broken_line_sse(a, b) < prm.significance)

    def _turn(self, coef: tuple[float, ...], a: int, b: int) -> float:
        """Change of the wall's direction (radians) along an arc over the planes [a, b)."""
        zz = self.z[a:b][self.use[a:b]]
        if zz.size < 2:
            return 0.0
        s0, s1 = _arc_slope(coef, zz[0]), _arc_slope(coef, zz[-1])
        return float(abs(np.arctan(s1) - np.arctan(s0)))

    def _bends(self, a: int, b: int, line: _Fit) -> float:
        """+1 / -1 when a parabola fits the piece better than its line (by a chi-square of 1)
        and bends concave / convex by at least a quarter of ``min_turn``; else 0."""
        m = self.w[a:b] > 0
        if np.count_nonzero(m) < _MIN_PLANES:
            return 0.0
        zz, rr, ww = self.z[a:b][m], self.r[a:b][m], self.w[a:b][m]
        u = zz - zz.mean()
        basis = np.stack([np.ones_like(u), u, u * u], axis=1)
        sq = np.sqrt(ww)
        c0, c1, c2 = np.linalg.lstsq(basis * sq[:, None], rr * sq, rcond=None)[0]
        e = rr - ((c2 * u + c1) * u + c0)
        if not float(ww @ (e * e)) < line.sse_w - 1.0:
            return 0.0
        s0, s1 = 2 * c2 * u[0] + c1, 2 * c2 * u[-1] + c1
        if abs(np.arctan(s1) - np.arctan(s0)) < 0.25 * self.prm.min_turn:
            return 0.0
        return 1.0 if c2 < 0 else -1.0

    def _broken_line_sse(self, a: int, b: int) -> float:
        """Least weighted SSE of two lines over [a, j) and [j, b), over all j."""
        m = self.w[a:b] > 0
        return _best_kink(self.z[a:b][m], self.r[a:b][m], self.w[a:b][m], None, np.inf)[0]

    def line_side(self, a: int, b: int, other: int, arc_above: bool) -> np.ndarray:
        """Usable planes of the straight neighbour within ``2 window`` of the piece [a, b)."""
        prm = self.prm
        if arc_above:
            idx = np.arange(self.below(self.zcut(a) - _LINE_SIDE_WINDOWS * prm.window, other), a)
        else:
            idx = np.arange(b, self.above(self.zcut(b) + _LINE_SIDE_WINDOWS * prm.window, other))
        return idx[self.use[idx]]

    def tangent_vs_kink(self, a: int, b: int, other: int, arc_above: bool,
                        sign: float) -> tuple[float, tuple[float, ...], float] | None:
        """Whether the piece [a, b) bends smoothly away from the straight planes next to it
        (below it, from ``other`` on, when ``arc_above``; else above it, up to ``other``).

        Returns (chi-square of the best kink minus that of the line + tangent arc, the arc
        (zc, rc, tube, sign), the tangent height), or None when the tangent arc does not fit or
        turns by less than ``min_turn`` along the piece."""
        key = ("tvk", a, b, other, arc_above, sign)
        if key in self._cache:
            return self._cache[key]  # type: ignore[return-value]
        out = None
        side = self.line_side(a, b, other, arc_above)
        piece = np.arange(a, b)[self.use[a:b]]
        if side.size >= _MIN_PLANES and piece.size >= _MIN_PLANES:
            idx = np.sort(np.r_[side, piece])
            zz, rr, ww = self.z[idx], self.r[idx], self.w[idx]
            zj = self.zcut(a) if arc_above else self.zcut(b)
            tan = _tangent_fit(zz, rr, ww, zj, self.prm.window, arc_above, sign)
            if tan is not None and self._turn(tan[2], a, b) >= self.prm.min_turn:
                # against the better of a continuous broken line and two free lines (a step)
                kink = min(_best_hinge(zz, rr, ww, zj, self.prm.window),
                           _best_kink(zz, rr, ww, zj, self.prm.window)[0] + _KINK_PARAM_CHI2)
                out = (kink - tan[0], tan[2], tan[1])
        self._cache[key] = out
        return out

    # ---- the clean-up rounds ------------------------------------------------------------

    def snap_onsets(self, cuts: list[int]) -> list[int]:
        """Move each break to the tangent point where a piece bends smoothly away from its
        straight neighbour (the break statistic peaks inside a fillet, not at its onset)."""
        cuts = list(cuts)
        for k in range(1, len(cuts) - 1):
            a, j, b = cuts[k - 1], cuts[k], cuts[k + 1]
            best = None
            zj = self.zcut(j)
            for arc_above in (True, False):
                pa, pb, other = (j, b, a) if arc_above else (a, j, b)
                # the bend may start up to a window before the break: look at it from there
                ea, eb = ((self.below(zj - self.prm.window, a), b) if arc_above
                          else (a, self.above(zj + self.prm.window, b)))
                line = self.fit(ea, eb, "line")
                if line is None or self.usable(pa, pb) < _MIN_PLANES:
                    continue
                sign = self._bends(ea, eb, line)
                if sign == 0.0:
                    continue
                got = self.tangent_vs_kink(pa, pb, other, arc_above, sign)
                if (got is not None and got[0] >= -_KINK_PARAM_CHI2
                        and (best is None or got[0] > best[0])):
                    best = got
            if best is not None:
                jj = self.cut_at(best[2], a, b)
                if self.usable(a, jj) >= _MIN_PLANES and self.usable(jj, b) >= _MIN_PLANES:
                    cuts[k] = jj
        return cuts

    def settle(self, cuts: list[int]) -> list[int]:
        """Bumps, short pieces, border refinement, classification and merges until stable."""
        cuts = self.snap_onsets(cuts)
        cuts = self.absorb_short(self.remove_bumps(cuts))
        cuts = self.refine(cuts, lines_only=True)
        seen = set()
        for _ in range(_MAX_ROUNDS):
            state = (tuple(cuts), self.use.tobytes())
            if state in seen:
                break
            seen.add(state)
            cuts = self.remove_bumps(cuts)
            cuts = self.absorb_short(cuts)
            cuts = self.merge(cuts)
            cuts = self.refine(cuts)
            cuts = self.merge(cuts)
        return cuts

    def remove_bumps(self, cuts: list[int]) -> list[int]:
        """Absorb runs of pieces up to ``max_bump`` long whose neighbours continue each other."""
        prm = self.prm
        while True:
            k = len(cuts) - 1  # pieces
            best = None
            for i in range(1, k - 1):
                for j in range(i, k - 1):
                    a, b = cuts[i], cuts[j + 1]  # the run [a, b)
                    if self.extent(a, b) > prm.max_bump:
                        break
                    p0 = self.below(self.zcut(a) - 2 * prm.window, cuts[i - 1])
                    n1 = self.above(self.zcut(b) + 2 * prm.window, cuts[j + 2])
                    if self.usable(p0, a) < _MIN_PLANES or self.usable(b, n1) < _MIN_PLANES:
                        continue
                    d, chi = self._gap_stats(p0, a, b, n1)
                    if (d <= 0.5 * prm.tol or chi <= prm.significance) and (
                            best is None or d < best[0]):
                        best = (d, i, j, p0, n1)
            if best is None:
                return cuts
            _, i, j, p0, n1 = best
            a, b = cuts[i], cuts[j + 1]
            both = np.r_[p0:a, b:n1]
            bridge = _fit_line(self.z[both], self.r[both], self.w[both])
            run = np.arange(a, b)[self.use[a:b]]
            if bridge is not None and run.size:
                dev = self.r[run] - _predict(bridge, self.z[run])
                if np.sqrt(np.mean(dev * dev)) > 0.5 * prm.tol:
                    self.ignore(a, b)
            cuts = cuts[:i] + cuts[j + 2:]

    def _gap_stats(self, p0: int, a: int, b: int, n1: int) -> tuple[float, float]:
        """split_stats of the planes [p0, a) and [b, n1), skipping the run [a, b)."""
        both = np.r_[p0:a, b:n1]
        z, r, w = self.z, self.r, self.w
        fl = _fit_line(z[p0:a], r[p0:a], w[p0:a])
        fr = _fit_line(z[b:n1], r[b:n1], w[b:n1])
        fb = _fit_line(z[both], r[both], w[both])
        if fl is None or fr is None or fb is None:
            return np.inf, np.inf
        excess_u = max(fb.sse_u - fl.sse_u - fr.sse_u, 0.0)
        excess_w = max(fb.sse_w - fl.sse_w - fr.sse_w, 0.0)
        return float(np.sqrt(excess_u / fb.n)), float(excess_w)

    def absorb_short(self, cuts: list[int]) -> list[int]:
        """Join pieces under ``min_length`` (or 4 usable planes) to the neighbour fitting best."""
        prm = self.prm
        while len(cuts) > 2:
            short = [k for k in range(len(cuts) - 1)
                     if self.extent(cuts[k], cuts[k + 1]) < prm.min_length
                     or self.usable(cuts[k], cuts[k + 1]) < _MIN_PLANES]
            if not short:
                return cuts
            k = min(short, key=lambda k: self.extent(cuts[k], cuts[k + 1]))
            options = [(self.merge_cost(cuts, kk)[0], kk) for kk in (k, k + 1)
                       if 1 <= kk <= len(cuts) - 2]
            _, kk = min(options)
            cuts = cuts[:kk] + cuts[kk + 1:]
        return cuts

    def merge_cost(self, cuts: list[int], k: int) -> tuple[float, float]:
        """(RMS excess, chi-square excess) of one model over pieces k-1 and k against the two."""
        left, right = self.piece(cuts, k - 1), self.piece(cuts, k)
        merged = cuts[:k] + cuts[k + 1:]
        union = self.piece(merged, k - 1)
        if union is None:
            return np.inf, np.inf
        sse_u = (left[1].sse_u if left else 0.0) + (right[1].sse_u if right else 0.0)
        sse_w = (left[1].sse_w if left else 0.0) + (right[1].sse_w if right else 0.0)
        n = max(union[1].n, 1)
        return (float(np.sqrt(max(union[1].sse_u - sse_u, 0.0) / n)),
                float(max(union[1].sse_w - sse_w, 0.0)))

    def merge(self, cuts: list[int]) -> list[int]:
        """Merge neighbours (best pair first) while one model fits the pair nearly as well."""
        prm = self.prm
        while len(cuts) > 2:
            best = None
            for k in range(1, len(cuts) - 1):
                d, chi = self.merge_cost(cuts, k)
                ok = d <= 0.5 * prm.tol or chi <= prm.significance
                lt, rt = self.piece(cuts, k - 1), self.piece(cuts, k)
                if not ok and lt is not None and rt is not None and SegmentKind.TORUS not in (lt[0], rt[0]):
                    # two straight pieces: merge when their border is no break (step 2's test)
                    # or when both are cylinders of about the same radius
                    ok = not self.is_break(cuts[k - 1], cuts[k], cuts[k + 1]) or (
                        lt[0] == rt[0] == SegmentKind.CYLINDER
                        and abs(lt[1].coef[0] - rt[1].coef[0]) <= prm.tol)
                if ok and (best is None or d < best[0]):
                    best = (d, k)
            if best is None:
                return cuts
            cuts = cuts[:best[1]] + cuts[best[1] + 1:]
        return cuts

    def refine(self, cuts: list[int], *, lines_only: bool = False) -> list[int]:
        """Move each border (within ``window``) to where the two pieces' models fit best.

        A border between a torus and a cylinder or cone goes to the tangent point of a joint
        fit when tangency fits; ``lines_only`` fits straight lines to every piece."""
        cuts = list(cuts)
        for _ in range(5):
            moved = False
            for k in range(1, len(cuts) - 1):
                a, j, b = cuts[k - 1], cuts[k], cuts[k + 1]
                lt = rt = None
                if not lines_only:
                    lt, rt = self.piece(cuts, k - 1), self.piece(cuts, k)
                    if lt is None or rt is None:
                        continue
                if lt is not None and rt is not None and SegmentKind.TORUS in (lt[0], rt[0]):
                    join = None
                    if (lt[0] == SegmentKind.TORUS) != (rt[0] == SegmentKind.TORUS):
                        join = self.tangent_join(cuts, k, lt, rt)
                    if join is not None:
                        best = self.cut_at(join[0], a, b)
                    else:
                        best = self.best_split(a, j, b, _KIND_OF_TYPE[lt[0]],
                                               _KIND_OF_TYPE[rt[0]])
                else:
                    got = self.local_kink(a, j, b)
                    best = j if got is None else got[0]
                if best != j:
                    cuts[k] = best
                    moved = True
            if not moved:
                break
        return cuts

    def local_kink(self, a: int, j: int, b: int) -> tuple[int, _Fit, _Fit] | None:
        """Best cut within ``window`` of cut j for two free lines fitted within
        ``3 window`` of it (inside the pieces [a, j), [j, b)): (cut, lower line, upper line).

        Local lines follow the wall near a border even where as-built distortion moves it away
        from the pieces' overall models."""
        prm = self.prm
        zj = self.zcut(j)
        lo, hi = self.below(zj - 3 * prm.window, a), self.above(zj + 3 * prm.window, b)
        idx = np.arange(lo, hi)[self.use[lo:hi]]
        if idx.size < 2 * _MIN_PLANES:
            return None
        zz, rr, ww = self.z[idx], self.r[idx], self.w[idx]
        _, i = _best_kink(zz, rr, ww, zj, prm.window)
        if i < 0:
            return None
        cut = int(idx[i])
        if (self.usable(a, cut) < _MIN_PLANES or self.usable(cut, b) < _MIN_PLANES
                or self.extent(a, cut) < prm.min_length or self.extent(cut, b) < prm.min_length):
            return None
        fl = _fit_line(zz[:i], rr[:i], ww[:i])
        fr = _fit_line(zz[i:], rr[i:], ww[i:])
        if fl is None or fr is None:
            return None
        return cut, fl, fr

    def cut_at(self, zt: float, a: int, b: int) -> int:
        """The cut index of a border at height zt between pieces spanning [a, b)."""
        jj = int(np.searchsorted(self.z, zt, "left"))
        return min(max(jj, a + 1), b - 1)

    def best_split(self, a: int, j: int, b: int, lk: str, rk: str) -> int:
        """The cut in [a, b) within ``window`` of cut j where models lk | rk fit best."""
        prm = self.prm
        fl, fr = self.fit(a, j, lk), self.fit(j, b, rk)
        best = (np.inf if fl is None or fr is None else fl.sse_w + fr.sse_w, j)
        zj = self.zcut(j)
        for jj in range(a + 1, b):
            if jj == j or abs(self.zcut(jj) - zj) > prm.window:
                continue
            if (self.usable(a, jj) < _MIN_PLANES or self.usable(jj, b) < _MIN_PLANES
                    or self.extent(a, jj) < prm.min_length
                    or self.extent(jj, b) < prm.min_length):
                continue
            fl = self.fit(a, jj, lk)
            fr = self.fit(jj, b, rk)
            if fl is None or fr is None:
                continue
            cost = fl.sse_w + fr.sse_w
            if cost < best[0] - 1e-12 * abs(best[0]):
                best = (cost, jj)
        return best[1]

    def tangent_join(self, cuts: list[int], k: int, lt: tuple[str, _Fit],
                     rt: tuple[str, _Fit]) -> tuple[float, tuple[float, ...]] | None:
        """Joint fit of a straight piece and a torus tangent to it across the border k.

        Returns (tangent height, arc (zc, rc, tube, sign)), or None when tangency fits
        significantly worse than a free line and a free arc (then the join is a corner)."""
        arc_above = rt[0] == SegmentKind.TORUS
        sign = (rt[1] if arc_above else lt[1]).coef[3]
        a, j, b = cuts[k - 1], cuts[k], cuts[k + 1]
        key = ("join", a, j, b, arc_above, sign)
        if key not in self._cache:
            self._cache[key] = self._tangent_join(a, j, b, arc_above, sign)
        return self._cache[key]  # type: ignore[return-value]

    def _tangent_join(self, a: int, j: int, b: int, arc_above: bool,
                      sign: float) -> tuple[float, tuple[float, ...]] | None:
        prm = self.prm
        if arc_above:
            side, piece = self.line_side(j, b, a, True), np.arange(j, b)
        else:
            side, piece = self.line_side(a, j, b, False), np.arange(a, j)
        piece = piece[self.use[piece]]
        if side.size < _MIN_PLANES or piece.size < _MIN_PLANES:
            return None
        idx = np.sort(np.r_[side, piece])
        zz, rr, ww = self.z[idx], self.r[idx], self.w[idx]
        tan = _tangent_fit(zz, rr, ww, self.zcut(j), prm.window, arc_above, sign)
        if tan is None:
            return None
        sse_w, zt, coef, sse_u = tan
        on_arc = zz >= zt if arc_above else zz < zt
        fl = _fit_line(zz[~on_arc], rr[~on_arc], ww[~on_arc])
        fa = _fit_arc(zz[on_arc], rr[on_arc], ww[on_arc])
        if fl is not None and fa is not None:
            d = np.sqrt(max(sse_u - fl.sse_u - fa.sse_u, 0.0) / zz.size)
            if not (d <= 0.5 * prm.tol or sse_w - fl.sse_w - fa.sse_w <= prm.significance):
                return None
        if not self.zcut(a) < zt < self.zcut(b):
            return None
        return zt, coef

    # ---- output -------------------------------------------------------------------------

    def to_segments(self, cuts: list[int]) -> list[Segment]:
        pieces: list[tuple[str, _Fit]] = []
        for k in range(len(cuts) - 1):
            c = self.piece(cuts, k)
            if c is None:  # cannot happen after absorb_short; keep a flat piece
                c = (SegmentKind.CYLINDER, _Fit("const", (float(np.median(self.r)),), 0.0, 0.0, 0))
            pieces.append(c)
        arcs: dict[int, tuple[float, ...]] = {}
        borders = [float(self.z[0])]
        for k in range(1, len(cuts) - 1):
            (lt, lf), (rt, rf) = pieces[k - 1], pieces[k]
            j = cuts[k]
            zlo, zhi = float(self.z[j - 1]), float(self.z[j])
            border = 0.5 * (zlo + zhi)
            if (lt == SegmentKind.TORUS) != (rt == SegmentKind.TORUS):
                join = self.tangent_join(cuts, k, pieces[k - 1], pieces[k])
                if join is not None:
                    border = join[0]
                    arcs[k if rt == SegmentKind.TORUS else k - 1] = join[1]
            elif lf.kind != "arc" and rf.kind != "arc":
                got = self.local_kink(cuts[k - 1], j, cuts[k + 1])
                if got is not None and got[0] == j:
                    lf, rf = got[1], got[2]
                s0, s1 = _slope(lf, 0.0), _slope(rf, 0.0)
                if abs(s1 - s0) > 1e-9:
                    zx = (float(_predict(lf, 0.0)) - float(_predict(rf, 0.0))) / (s1 - s0)
                    # lines meeting within 2 planes of the cut: a kink there (the border may
                    # pass a plane to reach it); else a step, at the cut
                    zlo = float(self.z[max(j - 3, cuts[k - 1] + _MIN_PLANES - 1)])
                    zhi = float(self.z[min(j + 2, cuts[k + 1] - _MIN_PLANES)])
                    if zlo <= zx <= zhi:
                        border = float(zx)
            borders.append(float(border))
        borders.append(float(self.z[-1]))
        for k in range(1, len(borders) - 1):  # never out of order (cannot happen; be safe)
            if not borders[k - 1] < borders[k] < borders[k + 1]:
                borders[k] = self.zcut(cuts[k])
        out = []
        for k, (typ, fit) in enumerate(pieces):
            z0, z1 = borders[k], borders[k + 1]
            if typ != SegmentKind.TORUS:
                fit = self.robust_refit(cuts[k], cuts[k + 1], fit)
            if typ == SegmentKind.CYLINDER:
                params = {"radius": float(fit.coef[0])}
            elif typ == SegmentKind.CONE:
                params = {"radius_bottom": float(_predict(fit, z0)),
                          "radius_top": float(_predict(fit, z1))}
            else:
                zc, rc, tube, sign = arcs.get(k, fit.coef)
                params = {"center_z": float(zc), "center_r": float(rc),
                          "tube_radius": float(tube), "sign": float(sign)}
            out.append(Segment(typ, float(z0), float(z1), params))
        return out


    def robust_refit(self, a: int, b: int, fit: _Fit) -> _Fit:
        """The const or line model of planes [a, b) refitted without the planes farther than
        ``max(4 sigma, 2 tol)`` from ``fit`` (deterioration the bump rule did not catch)."""
        z, r, w = self.z[a:b], self.r[a:b], self.w[a:b].copy()
        sigma = 1.0 / np.sqrt(self.w0[a:b])
        far = np.abs(r - _predict(fit, z)) > np.maximum(4.0 * sigma, 2.0 * self.prm.tol)
        if not np.any(far & (w > 0)) or np.count_nonzero(~far & (w > 0)) < _MIN_PLANES:
            return fit
        w[far] = 0.0
        refit = _fit_kind(fit.kind, z, r, w)
        return fit if refit is None else refit


# --------------------------------------------------------------------------------------------
# joint fits across a border


def _sse_from_sums(s: np.ndarray) -> np.ndarray:
    """Weighted SSE of LS lines from sums (w, wu, wv, wuu, wuv, wvv) along axis 0."""
    sw, su, sv, suu, suv, svv = s
    with np.errstate(invalid="ignore", divide="ignore"):
        cuu = suu - su * su / sw
        cuv = suv - su * sv / sw
        cvv = svv - sv * sv / sw
        sse = cvv - np.where(cuu > 0, cuv * cuv / cuu, 0.0)
    return np.where(sw > 0, np.maximum(sse, 0.0), np.inf)


def _split_candidates(z: np.ndarray, zj: float | None, window: float) -> np.ndarray:
    """Split indices i (left = z[:i], right = z[i:]) keeping _MIN_PLANES a side, within
    ``window`` of zj (any when zj is None)."""
    i = np.arange(_MIN_PLANES, z.size - _MIN_PLANES + 1)
    if zj is not None and i.size:
        zs = 0.5 * (z[i - 1] + z[i])
        i = i[np.abs(zs - zj) <= window]
    return i


def _best_kink(z: np.ndarray, r: np.ndarray, w: np.ndarray, zj: float | None,
               window: float) -> tuple[float, int]:
    """Least weighted SSE of two free lines split between consecutive planes (sorted z)."""
    i = _split_candidates(z, zj, window)
    if i.size == 0:
        return np.inf, -1
    if not w.sum() > 0:
        return np.inf, -1
    u, v = z - np.average(z, weights=w), r - np.average(r, weights=w)
    cols = np.stack([w, w * u, w * v, w * u * u, w * u * v, w * v * v])
    pre = np.concatenate([np.zeros((6, 1)), np.cumsum(cols, axis=1)], axis=1)
    sse = _sse_from_sums(pre[:, i]) + _sse_from_sums(pre[:, -1:] - pre[:, i])
    k = int(np.argmin(sse))
    return float(sse[k]), int(i[k])


def _best_hinge(z: np.ndarray, r: np.ndarray, w: np.ndarray, zj: float,
                window: float) -> float:
    """Least weighted SSE of a continuous broken line r = c0 + c1 (z - zs) + c2 max(z - zs, 0)
    with its knot zs on a 1 cm grid within ``window`` of zj, leaving _MIN_PLANES a side."""
    if z.size < 2 * _MIN_PLANES:
        return np.inf
    lo = max(zj - window, float(z[_MIN_PLANES - 1]))
    hi = min(zj + window, float(z[-_MIN_PLANES]))
    if not hi > lo:
        return np.inf
    zs = np.linspace(lo, hi, max(2, int(np.ceil((hi - lo) / 0.01)) + 1))
    u = z[None, :] - zs[:, None]
    basis = np.stack([np.ones_like(u), u, np.maximum(u, 0.0)], axis=2)  # (k, n, 3)
    bw = basis * w[None, :, None]
    normal = np.einsum("kni,knj->kij", bw, basis)
    rhs = np.einsum("kni,n->ki", bw, r)
    det = np.linalg.det(normal)
    ok = np.abs(det) > 1e-12 * np.abs(normal).max(axis=(1, 2)) ** 3
    if not np.any(ok):
        return np.inf
    coef = np.linalg.solve(normal[ok], rhs[ok][..., None])[..., 0]
    e = np.einsum("kni,ki->kn", basis[ok], coef) - r[None, :]
    return float(np.min((e * e) @ w))


def _tangent_center(c0: float, c1: float, zt: float, tube: float,
                    sign: float) -> tuple[float, float]:
    """Centre (zc, rc) of the arc of radius ``tube`` tangent to r = c0 + c1 z at z = zt."""
    rt = c0 + c1 * zt
    norm = np.sqrt(1.0 + c1 * c1)
    if sign > 0:  # the wall is the outer half: the centre is on the axis side
        return zt + tube * c1 / norm, rt - tube / norm
    return zt - tube * c1 / norm, rt + tube / norm


def _tangent_valid(z_arc: np.ndarray, p: np.ndarray, sign: float) -> bool:
    """Whether the tangent arc of parameters p = (c0, c1, zt, tube) covers z_arc as r(z)."""
    c0, c1, zt, tube = (float(v) for v in p)
    if not (np.isfinite(tube) and tube > 0):
        return False
    zc, _ = _tangent_center(c0, c1, zt, tube, sign)
    return bool(z_arc.size == 0 or np.max(np.abs(z_arc - zc)) < tube)


def _tangent_fit(z: np.ndarray, r: np.ndarray, w: np.ndarray, zj: float, window: float,
                 arc_above: bool, sign: float
                 ) -> tuple[float, float, tuple[float, ...], float] | None:
    """A line and an arc tangent to it, the arc above (or below) the tangent height zt.

    Planes sorted by z; zt is searched between planes within ``window`` of zj, then all four
    parameters (line c0, c1; zt; tube) are polished by least squares. Returns (weighted SSE,
    zt, arc (zc, rc, tube, sign), SSE) or None."""
    sw = np.sqrt(w)

    def residuals(p: np.ndarray) -> np.ndarray:
        c0, c1, zt, tube = p
        zc, rc = _tangent_center(c0, c1, zt, tube, sign)
        on_arc = z >= zt if arc_above else z < zt
        model = np.where(on_arc, _arc_eval((zc, rc, tube, sign), z), c0 + c1 * z)
        return (model - r) * sw

    best = None
    for i in _split_candidates(z, zj, window):
        zt = 0.5 * float(z[i - 1] + z[i])
        line_sel = slice(0, i) if arc_above else slice(i, None)
        arc_sel = slice(i, None) if arc_above else slice(0, i)
        line = _fit_line(z[line_sel], r[line_sel], w[line_sel])
        if line is None:
            continue
        got = _tangent_tube(z[arc_sel], r[arc_sel], w[arc_sel], line.coef, zt, sign)
        if got is None:
            continue
        cost = line.sse_w + got[1]
        if best is None or cost < best[0]:
            best = (cost, np.array([line.coef[0], line.coef[1], zt, got[0]]))
    if best is None:
        return None
    cost, p = best
    sol = least_squares(residuals, p, jac=lambda q: _tangent_jacobian(q, z, sw, arc_above, sign),
                        x_scale=np.array([0.01, 0.01, 0.01, 0.1]), method="lm")
    if sol.success and np.all(np.isfinite(sol.x)) and 2 * sol.cost < cost:
        zt = float(sol.x[2])
        on_arc = z >= zt if arc_above else z < zt
        if _tangent_valid(z[on_arc], sol.x, sign) and on_arc.sum() >= _MIN_PLANES and (
                (~on_arc).sum() >= _MIN_PLANES):
            p = sol.x
    c0, c1, zt, tube = (float(v) for v in p)
    zc, rc = _tangent_center(c0, c1, zt, tube, sign)
    res = residuals(p)
    e = res / sw
    return float(res @ res), zt, (zc, rc, tube, sign), float(e @ e)


def _tangent_jacobian(p: np.ndarray, z: np.ndarray, sw: np.ndarray, arc_above: bool,
                      sign: float) -> np.ndarray:
    """The Jacobian of :func:`_tangent_fit`'s residuals in p = (c0, c1, zt, tube), shape
    (planes, 4): the line's planes depend on c0, c1; the arc's on all four through its centre
    (:func:`_tangent_center`) and its radius. Which side of zt a plane is on is held fixed
    (scipy's finite differences, four residual evaluations a step, were most of the fit)."""
    c0, c1, zt, tube = (float(v) for v in p)
    norm = np.sqrt(1.0 + c1 * c1)
    zc, _ = _tangent_center(c0, c1, zt, tube, sign)
    on_arc = z >= zt if arc_above else z < zt
    u = z - zc
    q2 = tube * tube - u * u
    inside = on_arc & (q2 > 0)
    q = np.sqrt(np.where(inside, q2, 1.0))
    dm_dzc = np.where(inside, sign * u / q, 0.0)      # d model / d zc on the arc
    dm_dtube = np.where(inside, sign * tube / q, 0.0)  # d model / d tube, the centre held
    # d zc and d rc by (c0, c1, zt, tube): zc = zt + s tube c1 / norm, rc = c0 + c1 zt - s tube / norm
    dzc = np.array([0.0, sign * tube / norm**3, 1.0, sign * c1 / norm])
    drc = np.array([1.0, zt + sign * tube * c1 / norm**3, c1, -sign / norm])
    jac = dm_dzc[:, None] * dzc[None, :] + drc[None, :]
    jac[:, 3] += dm_dtube
    line = ~on_arc
    jac[line] = 0.0
    jac[line, 0] = 1.0
    jac[line, 1] = z[line]
    return jac * sw[:, None]


def _tangent_tube(z: np.ndarray, r: np.ndarray, w: np.ndarray, line: tuple[float, ...],
                  zt: float, sign: float) -> tuple[float, float] | None:
    """Best tube radius of an arc tangent to ``line`` at zt through (z, r): (tube, sse_w).

    The arc covers z (as a function r(z)) for tubes above a closed-form bound; the weighted
    SSE is minimised over log(tube) on two nested grids."""
    ok, tube, cost = _tube_kernel(z, r, w, float(line[0]), float(line[1]), float(zt), float(sign))
    return (tube, cost) if ok else None


@ngjit
def _tube_costs(z, r, w, zt, g, rt, norm, sign, grid, out):  # pragma: no cover - compiled
    """Weighted SSE of the tangent arc for every log(tube) of ``grid``, into ``out``."""
    for k in range(grid.size):
        tube = np.exp(grid[k])
        zc = zt + g * tube
        rc = rt - sign * tube / norm
        c = 0.0
        for i in range(z.size):
            u = z[i] - zc
            e = rc + sign * np.sqrt(max(tube * tube - u * u, 0.0)) - r[i]
            c += e * e * w[i]
        out[k] = c


@ngjit
def _tube_kernel(z, r, w, c0, c1, zt, sign):  # pragma: no cover - compiled
    """:func:`_tangent_tube` compiled: (ok, tube, sse_w); a 64-point grid of log(tube) from the
    bound to a flat arc, then three zooms of 17 points around the best (clipped to the range)."""
    norm = np.sqrt(1.0 + c1 * c1)
    g = (c1 if sign > 0 else -c1) / norm  # zc = zt + g * tube
    t_min = 0.0
    zlo = zhi = z[0] if z.size else 0.0
    for i in range(z.size):
        dz = z[i] - zt
        if dz > 0:
            t_min = max(t_min, dz / (1 + g))
        elif dz < 0:
            t_min = max(t_min, -dz / (1 - g))
        zlo = min(zlo, z[i])
        zhi = max(zhi, z[i])
    if not t_min > 0:
        return False, 0.0, 0.0
    t_min *= 1 + 1e-9
    t_max = max(1e3 * (1.0 + (zhi - zlo)), 10 * t_min)
    rt = c0 + c1 * zt
    lo, hi = np.log(t_min), np.log(t_max)
    grid = np.linspace(lo, hi, 64)  # numba's: numpy's values bit for bit
    c = np.empty(64)
    _tube_costs(z, r, w, zt, g, rt, norm, sign, grid, c)
    k = np.argmin(c)
    step = grid[1] - grid[0]
    cf = np.empty(17)
    best_t, best_c = grid[k], c[k]
    for _ in range(3):  # zoom in around the best grid point
        fine = np.linspace(best_t - step, best_t + step, 17)
        for j in range(17):
            fine[j] = min(max(fine[j], lo), hi)
        _tube_costs(z, r, w, zt, g, rt, norm, sign, fine, cf)
        kk = np.argmin(cf)
        best_t, best_c, step = fine[kk], cf[kk], fine[1] - fine[0]
    return True, np.exp(best_t), best_c
