"""Weighted model fits of a piece of a radius profile R(z) for the segmentation
(:mod:`furnace_wall.tasks.segments`): a constant, a line, a circular arc in the (z, r)
half-plane, the best kink of two lines, a hinge, and a line with a tangent arc.

Plane i weighs ``w[i]`` (1 / sigma^2 of the local noise, metres^-2); a fit reports its weighted
and unweighted sums of squares (:class:`_Fit`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from furnace_wall.tasks._jit import ngjit

_MIN_PLANES = 4  # usable planes a piece needs for a line (and an arc) fit


# --------------------------------------------------------------------------------------------
# model fits on one piece (z, r, w with w = 0 for planes to ignore)


@dataclass(frozen=True, slots=True)
class _Fit:
    """A model fitted to one piece: ``kind`` in {"const", "line", "arc"} and its coefficients."""

    kind: str
    coef: tuple[float, ...]  # const (R,), line (c0, c1) with R = c0 + c1 z, arc (zc, rc, a, sign)
    sse_w: float  # sum w e^2 (chi-square) over the usable planes
    sse_u: float  # sum e^2 (metres^2)
    n: int  # usable planes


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
