"""The simulator's numba ray caster: one scanner's azimuth x zenith grid onto the wall.

Rays are cast in the map frame of the true axis (Cartesian x, y about the axis along e1, e2 and
the frame height z). Every ray is first intersected analytically with the floor, the platform
ring and the pipes; the nearest such hit bounds the search for the wall crossing

    f(t) = rho(t) - r_wall(theta(t), z(t)) = 0,   rho = distance from the axis.

1. Shell. g_c(t) = rho(t) - R(z(t)) - c is convex along a ray within each profile segment (rho
   is convex along a line; cylinder, cone and outer-half torus radii are linear or concave in
   z), so the first crossing of the offset profile R + c is exact per segment (a quadratic for
   cylinders and cones, a safeguarded Newton from the segment's far end for tori). With
   c = -max_in (the deepest inward offset of distortion plus deterioration) this gives t_in:
   f < 0 before it and f(t_in) <= 0. Convexity also bounds the far end: g >= -max_in +
   g'(t_in)(t - t_in) inside one segment, so f >= 0 by t_in + (max_in + max_out) / g'(t_in)
   (else the crossing of R + max_out is solved for).
2. Monotone shell. If the least g' over the shell (at its entry or a segment entry, by
   convexity) exceeds the bound of |d offset / dt| (distortion, plus the steepest patch whose
   box the shell touches), f is increasing there: bracketed Newton from the crossing of R plus
   the previous row's offset. A Newton step is accepted without a new evaluation when the Taylor
   bound of the residual, K step^2 / 2 with K the curvature bound of f along the ray, is below
   the tolerance (and the step crosses no profile kink and stays within 1 cm).
3. Grazing rays (not monotone): over-relaxed sphere tracing from t_in with the Lipschitz bound
   of f, until f(t + u) >= f + f' u - K u^2 / 2 certifies a unique root nearby, then step 2's
   Newton on that bracket. This finds the first crossing even where a patch or bump makes f
   non-monotone.

Convergence: |f| < 2e-5 m. The wall arrives as one flat float64 buffer (``WallArrays.flat``):
passing many arrays through these small functions cost more than their arithmetic.

Noise comes in pre-drawn arrays (numpy ``default_rng`` of the scan), so results do not depend on
the number of threads: ``prange`` runs over columns, rows of a column run in order on one thread
(the previous row's offset is the next row's first guess).
"""

from __future__ import annotations

from typing import NamedTuple

import numba as nb
import numpy as np

from furnace_wall.tasks._jit import ngjit, ngjit_parallel
from furnace_wall.tasks.simulate.wall import (
    BOX_MARGIN_M,
    H_CELLINV,
    H_CELLW,
    H_CELLZ0,
    H_CURVD,
    H_MAXIN,
    H_MAXOUT,
    H_NCELL,
    H_NPATCH,
    H_NSEG,
    H_OCELL,
    H_OPATCH,
    H_OSEG,
    H_RPMAX,
    H_SLOPED,
    H_SLOPEP,
    PATCH_COLS,
    SEG_COLS,
    WallArrays,
    _segment_at,
    _segment_curv,
    _segment_radius,
    _wall_nb,
)

#: hit codes of the ``hit`` array
MISS, WALL, FLOOR, PIPE, PLATFORM = 0, 1, 2, 3, 4
HIT_NAMES = ("missing", "wall", "floor", "pipe", "platform")
#: stop when |f| (the radial residual) is below this, metres
TOLERANCE_M = 2e-5
_SPHERE_STEPS = 4000
#: slots of the scalar parameter vector of :func:`cast_scan`
(P_ZBOT, P_ZTOP, P_PLATZ, P_PLATRIN, P_PLATROUT, P_SIGMA, P_DROP, P_MAXRANGE, P_MINCOS,
 P_ALB_WALL, P_ALB_FLOOR, P_ALB_PIPE, P_ALB_PLAT, P_SIGMA_INT, P_DECAY) = range(15)
N_PARAMS = 15


class Scene(NamedTuple):
    """Everything a ray can hit, in the map frame of the true axis (metres)."""

    wall: WallArrays
    z_bottom_m: float          # floor plane (frame z); the wall spans [z_bottom, z_top]
    z_top_m: float             # rays inside the wall above this escape through the opening
    pipes: np.ndarray          # (n, 4): x, y, radius, z_top (frame) of vertical pipes
    platform: np.ndarray       # (3,): z (frame), inner and outer radius of a ring; zeros = none


class ScannerModel(NamedTuple):
    """Instrument parameters."""

    sigma_range_m: float = 0.0025
    dropout: float = 0.015
    max_range_m: float = 60.0
    min_cos_incidence: float = 0.02
    sigma_intensity: float = 0.015


# ---------------------------------------------------------------------------------------------
# crossings of the offset profile R(z) + c


@ngjit
def _seg_g(k, t, ox, oy, oz, dx, dy, dz, c, W):  # pragma: no cover - compiled
    """g = rho - R_k(z) - c and dg/dt at t on segment k's surface."""
    x = ox + t * dx
    y = oy + t * dy
    rho = np.sqrt(x * x + y * y)
    r, rp = _segment_radius(k, oz + t * dz, W)
    drho = (x * dx + y * dy) / rho if rho > 0 else np.sqrt(dx * dx + dy * dy)
    return rho - r - c, drho - rp * dz


@ngjit
def _convex_root(k, ta, tb, ox, oy, oz, dx, dy, dz, c, W):  # pragma: no cover - compiled
    """Root of the convex g on [ta, tb] with g(ta) < 0 <= g(tb): Newton from tb, bisection
    as the safeguard."""
    lo = ta
    hi = tb
    t = tb
    g, gp = _seg_g(k, t, ox, oy, oz, dx, dy, dz, c, W)
    for _ in range(100):
        if g >= 0.0:
            hi = t
        else:
            lo = t
        if abs(g) < 1e-10 or hi - lo < 1e-10:
            break
        tn = t - g / gp if gp > 0.0 else 0.5 * (lo + hi)
        if not (lo < tn < hi):
            tn = 0.5 * (lo + hi)
        t = tn
        g, gp = _seg_g(k, t, ox, oy, oz, dx, dy, dz, c, W)
    return t


@ngjit
def _crossing_in_segment(k, ta, tb, ox, oy, oz, dx, dy, dz, c, W):  # pragma: no cover
    """First t in [ta, tb] where the ray reaches the offset surface R_k + c of segment k, inf
    when it stays inside; the ray is inside at ta and g is convex on [ta, tb], so the crossing
    is unique."""
    o = int(W[H_OSEG]) + k * SEG_COLS
    code = W[o]
    if code == 2.0:
        gb, _ = _seg_g(k, tb, ox, oy, oz, dx, dy, dz, c, W)
        if gb < 0.0:
            return np.inf
        return _convex_root(k, ta, tb, ox, oy, oz, dx, dy, dz, c, W)
    # still inside at tb (a cheap test without roots): no crossing in this segment
    xb = ox + tb * dx
    yb = oy + tb * dy
    if code == 0.0:
        alpha = W[o + 3] + c
        beta = 0.0
        if xb * xb + yb * yb < alpha * alpha:
            return np.inf
    else:
        slope = (W[o + 4] - W[o + 3]) / (W[o + 2] - W[o + 1])
        rb = W[o + 3] + slope * (oz + tb * dz - W[o + 1]) + c
        if rb > 0.0 and xb * xb + yb * yb < rb * rb:
            return np.inf
        alpha = W[o + 3] + slope * (oz - W[o + 1]) + c
        beta = slope * dz
    a2 = dx * dx + dy * dy
    b = ox * dx + oy * dy
    qc = ox * ox + oy * oy - alpha * alpha
    if code == 0.0:
        # cylinder: the exit root of |o + t d|_h = R + c
        if a2 <= 0.0:
            return np.inf
        disc = b * b - a2 * qc
        if disc < 0.0:
            disc = 0.0
        sq = np.sqrt(disc)
        r = (qc / (-b - sq)) if b > 0.0 else ((sq - b) / a2)
        if r > tb:
            return np.inf
        return r if r > ta else ta
    # cone: rho = alpha + beta t
    qa = a2 - beta * beta
    qb = b - alpha * beta
    best = np.inf
    tol = 1e-9 * (1.0 + tb)
    if abs(qa) > 1e-14:
        disc = qb * qb - qa * qc
        if disc < 0.0:
            disc = 0.0
        sq = np.sqrt(disc)
        q = -(qb + sq) if qb >= 0.0 else -(qb - sq)
        r1 = q / qa
        r2 = qc / q if q != 0.0 else r1
        if ta - tol <= r1 <= tb + tol and alpha + beta * r1 >= 0.0:
            best = r1
        if ta - tol <= r2 <= tb + tol and alpha + beta * r2 >= 0.0 and r2 < best:
            best = r2
    elif qb != 0.0:
        r = -qc / (2.0 * qb)
        if ta - tol <= r <= tb + tol:
            best = r
    if best < np.inf:
        return min(max(best, ta), tb)
    return _convex_root(k, ta, tb, ox, oy, oz, dx, dy, dz, c, W)


@ngjit
def _first_crossing(ox, oy, oz, dx, dy, dz, c, W, t0, t1):  # pragma: no cover - compiled
    """First t in [t0, t1] where the ray reaches R(z) + c (inf if none); inside at t0.
    Returns (t, segment index at t)."""
    n = int(W[H_NSEG])
    os = int(W[H_OSEG])
    k = _segment_at(oz + t0 * dz, W)
    ta = t0
    inv_dz = 1.0 / dz if dz != 0.0 else 0.0
    while True:
        last = False
        if dz > 0.0 and k < n - 1:
            tb = (W[os + k * SEG_COLS + 2] - oz) * inv_dz
            nxt = k + 1
        elif dz < 0.0 and k > 0:
            tb = (W[os + k * SEG_COLS + 1] - oz) * inv_dz
            nxt = k - 1
        else:
            tb = t1
            nxt = k
            last = True
        if tb >= t1:
            tb = t1
            last = True
        if tb > ta:
            t = _crossing_in_segment(k, ta, tb, ox, oy, oz, dx, dy, dz, c, W)
            if t < np.inf:
                return t, k
        if last:
            return np.inf, k
        k = nxt
        if tb > ta:
            ta = tb


# ---------------------------------------------------------------------------------------------
# the wall function along a ray


@ngjit
def _wall_f(t, ox, oy, oz, dx, dy, dz, W):  # pragma: no cover - compiled
    """f = rho - r_wall, df/dt, |grad F| / |df/dt| ingredients, the offset r_wall - R and a
    near patch's curvature bound at t: (f, fp, q = r_theta / rho, r_z, offset, curvature)."""
    x = ox + t * dx
    y = oy + t * dy
    z = oz + t * dz
    rho = np.sqrt(x * x + y * y)
    inv = 1.0 / rho
    c = x * inv
    s = y * inv
    rw, r_th, r_z, radius, curv = _wall_nb(c, s, z, W)
    drho = (x * dx + y * dy) * inv
    dth = (x * dy - y * dx) * inv * inv
    fp = drho - r_th * dth - r_z * dz
    return rho - rw, fp, r_th * inv, r_z, rw - radius, curv


@ngjit
def _near_patch(x0, y0, z0, x1, y1, z1, W):  # pragma: no cover - compiled
    """The largest slope and curvature bounds of the patches whose boxes the shell between
    two points may touch (zeros if none)."""
    zlo = min(z0, z1) - 0.01
    zhi = max(z0, z1) + 0.01
    slope = 0.0
    curv = 0.0
    op = int(W[H_OPATCH])
    n_cell = int(W[H_NCELL])
    c_lo = int(np.floor((zlo - W[H_CELLZ0]) * W[H_CELLINV])) if zlo > W[H_CELLZ0] else 0
    c_hi = int(np.floor((zhi - W[H_CELLZ0]) * W[H_CELLINV])) if zhi > W[H_CELLZ0] else -1
    c_hi = min(c_hi, n_cell - 1)
    have_dirs = False
    c0 = s0 = c1 = s1 = orient = 0.0
    for cell in range(c_lo, c_hi + 1):
        oc = int(W[H_OCELL]) + cell * int(W[H_CELLW])
        for m in range(int(W[oc])):
            o = op + int(W[oc + 1 + m]) * PATCH_COLS
            if zhi <= W[o + 7] or zlo >= W[o + 8]:
                continue
            if not have_dirs:
                r0 = np.sqrt(x0 * x0 + y0 * y0)
                r1 = np.sqrt(x1 * x1 + y1 * y1)
                c0 = x0 / r0
                s0 = y0 / r0
                c1 = x1 / r1
                s1 = y1 / r1
                orient = c0 * s1 - s0 * c1
                have_dirs = True
            cm = W[o + 9]
            pc = W[o + 1]
            ps = W[o + 2]
            near = cm <= -1.0 or c0 * pc + s0 * ps >= cm or c1 * pc + s1 * ps >= cm
            if not near:
                # the patch centre between the two end directions (the shell's arc is short)
                a = c0 * ps - s0 * pc
                b = pc * s1 - ps * c1
                if c0 * pc + s0 * ps > 0.0:
                    near = (a >= 0.0 and b >= 0.0) if orient >= 0.0 else (a <= 0.0 and b <= 0.0)
            if near:
                slope = max(slope, W[o + 10])
                curv = max(curv, W[o + 11])
    return slope, curv


@ngjit
def _min_slope(t_in, t_hi, ox, oy, oz, dx, dy, dz, W):  # pragma: no cover - compiled
    """Lower bound of d(rho - R(z))/dt over [t_in, t_hi]: the minimum over the segment
    entries, g being convex within each segment."""
    k = _segment_at(oz + t_in * dz, W)
    _, m = _seg_g(k, t_in, ox, oy, oz, dx, dy, dz, 0.0, W)
    z_hi = oz + t_hi * dz
    n = int(W[H_NSEG])
    os = int(W[H_OSEG])
    if dz > 0.0:
        while k < n - 1 and W[os + k * SEG_COLS + 2] < z_hi:
            tb = (W[os + k * SEG_COLS + 2] - oz) / dz
            k += 1
            _, g1 = _seg_g(k, tb, ox, oy, oz, dx, dy, dz, 0.0, W)
            m = min(m, g1)
    elif dz < 0.0:
        while k > 0 and W[os + k * SEG_COLS + 1] > z_hi:
            tb = (W[os + k * SEG_COLS + 1] - oz) / dz
            k -= 1
            _, g1 = _seg_g(k, tb, ox, oy, oz, dx, dy, dz, 0.0, W)
            m = min(m, g1)
    return m


@ngjit
def _solve_shell(t, lo, hi, grazing, lip, curv_p, closed, ox, oy, oz, dx, dy, dz, W
                 ):  # pragma: no cover - compiled
    """The first root of f in the shell [lo, hi] (f(lo) <= 0; f(hi) >= 0 when ``closed``).

    Not grazing (f increasing in the shell): bracketed Newton from t, a step being taken
    without evaluating f again when the Taylor bound of the residual there,
    curvature * step^2 / 2, is below the tolerance (no profile kink in between, a step under 1 cm).
    Grazing: over-relaxed sphere tracing from lo with the Lipschitz bound ``lip`` of f, until
    the quadratic bound f(t + u) >= f + f' u - K u^2 / 2 certifies a unique root in [t, t + u]
    that is then found by the bracketed Newton.

    Returns (t, f', |grad F|, offset, evaluations, status) with t = inf when the open shell
    holds no root; status 0 converged, 1 grazing, 2 not converged.
    """
    evals = 0
    status = 0
    fp = 0.0
    q = 0.0
    rz = 0.0
    off = 0.0
    curv0 = W[H_CURVD]
    if grazing:
        status = 1
        omega = 1.6
        t = lo
        t_prev = lo
        f_prev = 0.0
        step_prev = 0.0
        certified = False
        for _ in range(_SPHERE_STEPS):
            f, fp, q, rz, off, cp = _wall_f(t, ox, oy, oz, dx, dy, dz, W)
            evals += 1
            if omega > 1.0 and step_prev > 0.0 and (
                    f > -TOLERANCE_M or (-f_prev - f) / lip < step_prev):
                # the relaxed step may have skipped a root: redo it as a plain step
                omega = 1.0
                t = t_prev - f_prev / lip
                step_prev = 0.0
                continue
            if f > -TOLERANCE_M:
                return t, fp, np.sqrt(1.0 + q * q + rz * rz), off, evals, status
            z0 = oz + t * dz
            k = _segment_at(z0, W)
            curv = curv0 + _segment_curv(k, W) * dz * dz + curv_p
            disc = fp * fp + 2.0 * curv * f
            if fp > 0.0 and disc > 0.0:
                u = (fp - np.sqrt(disc)) / curv
                if t + u <= hi and _segment_at(z0 + u * dz, W) == k:
                    lo = t
                    hi = t + u
                    t = t - f / fp if -f / fp < u else t + 0.5 * u
                    certified = True
                    break
            step = -omega * f / lip
            t_prev = t
            f_prev = f
            step_prev = step
            t += step
            if t > hi:
                if omega > 1.0:
                    omega = 1.0
                    t = t_prev - f_prev / lip
                    step_prev = 0.0
                    if t <= hi:
                        continue
                if not closed:
                    return np.inf, 0.0, 1.0, 0.0, evals, status
                # (rounding) the root lies in [t_prev, hi]
                lo = t_prev
                t = 0.5 * (lo + hi)
                certified = True
                break
        if not certified:
            # not converged (a near-tangent ray): settle for a bracketed root beyond t
            status = 2
            lo = t
            t = 0.5 * (lo + hi)
    for _ in range(200):
        f, fp, q, rz, off, cp = _wall_f(t, ox, oy, oz, dx, dy, dz, W)
        evals += 1
        if abs(f) < TOLERANCE_M:
            return t, fp, np.sqrt(1.0 + q * q + rz * rz), off, evals, status
        if f < 0.0:
            lo = t
        else:
            hi = t
        if hi - lo < 1e-12:
            return t, fp, np.sqrt(1.0 + q * q + rz * rz), off, evals, status
        if fp > 0.0:
            tn = t - f / fp
            if lo < tn < hi:
                step = tn - t
                z0 = oz + t * dz
                k = _segment_at(z0, W)
                curv = curv0 + _segment_curv(k, W) * dz * dz + cp
                if (0.5 * curv * step * step < TOLERANCE_M and abs(step) < BOX_MARGIN_M
                        and _segment_at(z0 + step * dz, W) == k):
                    return tn, fp, np.sqrt(1.0 + q * q + rz * rz), off + f, evals, status
                t = tn
                continue
        t = 0.5 * (lo + hi)
    return t, fp, np.sqrt(1.0 + q * q + rz * rz), off, evals, 2


@ngjit
def _cast_wall(ox, oy, oz, dx, dy, dz, t_lim, guess, W):  # pragma: no cover - compiled
    """First wall crossing in [0, t_lim]: (t, f', |grad F|, offset, evaluations, status),
    t = inf when none."""
    max_in = W[H_MAXIN]
    max_out = W[H_MAXOUT]
    t_in, k_in = _first_crossing(ox, oy, oz, dx, dy, dz, -max_in, W, 0.0, t_lim)
    if t_in == np.inf:
        return np.inf, 0.0, 1.0, guess, 0, 0
    # the shell's far end: within one segment g >= -max_in + g'(t_in) (t - t_in) by convexity,
    # so g reaches max_out by t_in + (max_in + max_out) / g'(t_in); otherwise solve for it
    x_in = ox + t_in * dx
    y_in = oy + t_in * dy
    z_in = oz + t_in * dz
    r_in, rp_in = _segment_radius(k_in, z_in, W)
    m = (x_in * dx + y_in * dy) / (r_in - max_in) - rp_in * dz
    fast = False
    closed = False
    t_hi = t_lim
    if m > 0.0:
        t_b = t_in + (max_in + max_out) / m
        if _segment_at(oz + min(t_b, t_lim) * dz, W) == k_in:
            fast = True
            closed = t_b <= t_lim
            t_hi = t_b if closed else t_lim
    if not fast:
        t_out, _ = _first_crossing(ox, oy, oz, dx, dy, dz, max_out, W, t_in, t_lim)
        closed = t_out < np.inf
        t_hi = t_out if closed else t_lim
        m = _min_slope(t_in, t_hi, ox, oy, oz, dx, dy, dz, W)
    # bound of |d(offset)/dt|, with the patches' share only when the shell may touch one
    slope = 1.1 * (W[H_SLOPED] + W[H_SLOPEP])
    curv_p = 0.0
    if m <= slope:
        slope = 1.1 * W[H_SLOPED]
        if W[H_NPATCH] > 0:
            sp, curv_p = _near_patch(x_in, y_in, z_in, ox + t_hi * dx, oy + t_hi * dy,
                                     oz + t_hi * dz, W)
            slope += 1.1 * sp
    evals = 0
    if m > slope:
        # f is increasing in the shell: a unique root (or none if the shell is open)
        if not closed:
            f, fp, q, rz, off, cp = _wall_f(t_hi, ox, oy, oz, dx, dy, dz, W)
            evals += 1
            if f < 0.0:
                return np.inf, 0.0, 1.0, guess, evals, 0
        # start where rho - R crosses the previous row's offset
        g = min(max(guess, -max_in), max_out)
        if fast:
            t = _crossing_in_segment(k_in, t_in, t_hi, ox, oy, oz, dx, dy, dz, g, W)
        else:
            t, _ = _first_crossing(ox, oy, oz, dx, dy, dz, g, W, t_in, t_hi)
        if not (t_in < t < t_hi):
            t = 0.5 * (t_in + t_hi)
        t, fp, gr, off, n, status = _solve_shell(t, t_in, t_hi, False, 1.0, curv_p, closed,
                                                 ox, oy, oz, dx, dy, dz, W)
        return t, fp, gr, off, evals + n, status
    lip = 1.0 + W[H_RPMAX] * abs(dz) + slope
    return _solve_shell(t_in, t_in, t_hi, True, lip, curv_p, closed, ox, oy, oz, dx, dy, dz, W)


# ---------------------------------------------------------------------------------------------
# one scan


@ngjit_parallel
def _cast_scan(origin, rot, cos_az, sin_az, cos_ze, sin_ze, W, pipes, prm, n_range, n_int,
               u_drop, xyz, intensity, hit, counts):  # pragma: no cover - compiled
    ox = origin[0]
    oy = origin[1]
    oz = origin[2]
    n_col = cos_az.shape[0]
    n_row = cos_ze.shape[0]
    z_bot = prm[P_ZBOT]
    z_top = prm[P_ZTOP]
    plat_z = prm[P_PLATZ]
    plat_rin2 = prm[P_PLATRIN] * prm[P_PLATRIN]
    plat_rout2 = prm[P_PLATROUT] * prm[P_PLATROUT]
    has_plat = prm[P_PLATROUT] > 0.0
    sigma = prm[P_SIGMA]
    p_drop = prm[P_DROP]
    max_range = prm[P_MAXRANGE]
    min_cos = prm[P_MINCOS]
    decay = prm[P_DECAY]
    sigma_int = prm[P_SIGMA_INT]
    n_pipe = pipes.shape[0]
    for j in nb.prange(n_col):
        guess = 0.0         # the wall offset of the last row that hit the wall
        n_eval = 0
        n_graze = 0
        n_fail = 0
        for i in range(n_row):
            # scanner-frame direction, then the map frame
            sx = sin_ze[i] * cos_az[j]
            sy = sin_ze[i] * sin_az[j]
            sz = cos_ze[i]
            dx = rot[0, 0] * sx + rot[0, 1] * sy + rot[0, 2] * sz
            dy = rot[1, 0] * sx + rot[1, 1] * sy + rot[1, 2] * sz
            dz = rot[2, 0] * sx + rot[2, 1] * sy + rot[2, 2] * sz
            t_best = np.inf
            kind = MISS
            cos_inc = 0.0
            albedo = 0.0
            # floor and platform planes
            if dz < 0.0:
                t = (z_bot - oz) / dz
                if t > 0.0:
                    t_best = t
                    kind = FLOOR
                    cos_inc = -dz
                    albedo = prm[P_ALB_FLOOR]
            if has_plat and dz != 0.0:
                t = (plat_z - oz) / dz
                if 0.0 < t < t_best:
                    px = ox + t * dx
                    py = oy + t * dy
                    r2 = px * px + py * py
                    if plat_rin2 <= r2 <= plat_rout2:
                        t_best = t
                        kind = PLATFORM
                        cos_inc = abs(dz)
                        albedo = prm[P_ALB_PLAT]
            # pipes (vertical cylinders parallel to the axis)
            a2 = dx * dx + dy * dy
            if a2 > 0.0:
                for p in range(n_pipe):
                    px = ox - pipes[p, 0]
                    py = oy - pipes[p, 1]
                    rr = pipes[p, 2]
                    b = px * dx + py * dy
                    if b >= 0.0:
                        continue
                    cc = px * px + py * py - rr * rr
                    disc = b * b - a2 * cc
                    if disc <= 0.0:
                        continue
                    t = (-b - np.sqrt(disc)) / a2
                    if 0.0 < t < t_best:
                        zt = oz + t * dz
                        if z_bot <= zt <= pipes[p, 3]:
                            t_best = t
                            kind = PIPE
                            nx = (px + t * dx) / rr
                            ny = (py + t * dy) / rr
                            cos_inc = abs(nx * dx + ny * dy)
                            albedo = prm[P_ALB_PIPE]
            # the wall, within the z range of the profile and before any occluder
            t_lim = min(t_best, max_range)
            if dz > 0.0:
                t_lim = min(t_lim, (z_top - oz) / dz)
            elif dz < 0.0:
                t_lim = min(t_lim, (z_bot - oz) / dz)
            tw, fp, gr, off, n_ev, status = _cast_wall(ox, oy, oz, dx, dy, dz, t_lim, guess, W)
            n_eval += n_ev
            if status == 1:
                n_graze += 1
            elif status == 2:
                n_fail += 1
            if tw < np.inf:
                t_best = tw
                kind = WALL
                cos_inc = abs(fp) / gr
                albedo = prm[P_ALB_WALL]
                guess = off
            if kind == MISS or t_best > max_range or cos_inc < min_cos or u_drop[j, i] < p_drop:
                xyz[j, i, 0] = np.nan
                xyz[j, i, 1] = np.nan
                xyz[j, i, 2] = np.nan
                intensity[j, i] = 0.5
                hit[j, i] = MISS
                continue
            rng = t_best + sigma * n_range[j, i]
            xyz[j, i, 0] = rng * sx
            xyz[j, i, 1] = rng * sy
            xyz[j, i, 2] = rng * sz
            val = (albedo * (0.3 + 0.7 * cos_inc) * decay / (decay + t_best)
                   + sigma_int * n_int[j, i])
            intensity[j, i] = min(max(val, 0.0), 1.0)
            hit[j, i] = kind
        counts[j, 0] = n_eval
        counts[j, 1] = n_graze
        counts[j, 2] = n_fail


def cast_scan(scene: Scene, scanner: ScannerModel, position_local: np.ndarray,
              rotation: np.ndarray, azimuth_rad: np.ndarray, zenith_rad: np.ndarray,
              noise_range: np.ndarray, noise_intensity: np.ndarray, uniform_drop: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Cast one scan's grid of rays.

    Parameters
    ----------
    scene : Scene
        Wall and occluders in the map frame of the true axis.
    scanner : ScannerModel
        Noise, dropout, range limit.
    position_local : array (3,)
        Scanner position: x, y about the axis (along e1, e2) and frame z, metres.
    rotation : array (3, 3)
        Maps scanner-frame directions to the map frame's Cartesian axes (e1, e2, direction).
    azimuth_rad, zenith_rad : 1-D arrays
        Column azimuths and row zenith angles in the scanner frame (radians; zenith 0 = up).
    noise_range, noise_intensity, uniform_drop : arrays (columns, rows)
        Standard normal, standard normal and uniform [0, 1) draws.

    Returns
    -------
    xyz : float64 (columns, rows, 3)
        Scanner-frame points, NaN for missing returns.
    intensity : float32 (columns, rows)
        In [0, 1]; 0.5 for missing returns.
    hit : uint8 (columns, rows)
        What each ray hit: 0 missing, 1 wall, 2 floor, 3 pipe, 4 platform.
    counts : int64 (columns, 3)
        Per column: wall-function evaluations, grazing rays sphere-traced, unconverged rays.

    Raises
    ------
    ValueError
        When an array has the wrong shape.
    """
    az = np.ascontiguousarray(azimuth_rad, dtype=np.float64)
    ze = np.ascontiguousarray(zenith_rad, dtype=np.float64)
    shape = (az.shape[0], ze.shape[0])
    for name, arr in (("noise_range", noise_range), ("noise_intensity", noise_intensity),
                      ("uniform_drop", uniform_drop)):
        if arr.shape != shape:
            raise ValueError(f"{name} has shape {arr.shape}, expected {shape}")
    rot = np.ascontiguousarray(rotation, dtype=np.float64)
    if rot.shape != (3, 3):
        raise ValueError(f"rotation has shape {rot.shape}, expected (3, 3)")
    seg = scene.wall.seg
    if np.any((seg[:, 0] == 2) & (seg[:, 6] < 0)):
        raise ValueError("the ray caster needs tori with sign +1 (outer half of the tube): "
                         "the profile must be concave there")
    plat = np.asarray(scene.platform, dtype=np.float64)
    prm = np.zeros(N_PARAMS)
    prm[P_ZBOT], prm[P_ZTOP] = scene.z_bottom_m, scene.z_top_m
    prm[P_PLATZ], prm[P_PLATRIN], prm[P_PLATROUT] = plat
    prm[P_SIGMA], prm[P_DROP] = scanner.sigma_range_m, scanner.dropout
    prm[P_MAXRANGE], prm[P_MINCOS] = scanner.max_range_m, scanner.min_cos_incidence
    prm[P_ALB_WALL], prm[P_ALB_FLOOR], prm[P_ALB_PIPE], prm[P_ALB_PLAT] = 0.85, 0.6, 0.45, 0.35
    prm[P_SIGMA_INT], prm[P_DECAY] = scanner.sigma_intensity, 80.0
    xyz = np.empty(shape + (3,), dtype=np.float64)
    intensity = np.empty(shape, dtype=np.float32)
    hit = np.empty(shape, dtype=np.uint8)
    counts = np.zeros((shape[0], 3), dtype=np.int64)
    _cast_scan(np.asarray(position_local, dtype=np.float64), rot, np.cos(az), np.sin(az),
               np.cos(ze), np.sin(ze), scene.wall.flat,
               np.ascontiguousarray(scene.pipes, dtype=np.float64).reshape(-1, 4), prm,
               noise_range, noise_intensity, uniform_drop, xyz, intensity, hit, counts)
    return xyz, intensity, hit, counts


__all__ = ["FLOOR", "HIT_NAMES", "MISS", "PIPE", "PLATFORM", "WALL", "Scene", "ScannerModel",
           "cast_scan"]
