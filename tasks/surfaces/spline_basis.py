"""Bicubic B-spline surfaces r = S(theta, z) of the unrolled wall: basis, evaluation, normal eqs.

The shared machinery of the ``bspline`` and ``robust`` reference surfaces (numba kernels), and
the radius-profile table their pass kernels evaluate per point.

Grid
----
A :class:`SplineGrid` is periodic and uniform in theta: ``n_theta`` spans of width
h_theta = 2 pi / n_theta and as many control points, control point ``i`` centred on the knot
theta = i h_theta; a point in span s (theta in [s h, (s + 1) h)) with local t in [0, 1) uses the
control points s - 1, s, s + 1, s + 2 (mod n_theta) with the uniform cubic weights
(1 - t)^3 / 6, (3t^3 - 6t^2 + 4) / 6, (-3t^3 + 3t^2 + 3t + 1) / 6, t^3 / 6: value and first and
second derivatives are continuous everywhere, across theta = 0 = 2 pi too (no seam). In z it is
clamped (open) and uniform: ``n_z`` spans of width h_z over [z_min, z_max], knots
(z_min x 4, interior knots, z_max x 4), ``n_z + 3`` control points; span s uses control points
s .. s + 3. Outside [z_min, z_max] the end span's polynomial is extended (s clamped to
0 .. n_z - 1, t outside [0, 1]). Control points are stored as ``ctrl[i_theta, i_z]``.

Evaluation per cell
-------------------
The surfaces' ``evaluate`` and ``difference`` (the raster's per-point cost) use each cell's
bicubic in power form, S = sum_pq A[p, q] t_u^p t_v^q (:func:`cell_coefficients`, 16 numbers a
cell, computed once per surface): a point costs two Horner schemes (value and both derivatives)
instead of the 4 + 4 basis functions and the 16 control points of :func:`evaluate_spline`,
which gives the same values to rounding (1e-15 m) in less time per point (the raster tasks in
``benchmarks/bench_profile.py``).

Normal equations without gathering points
-----------------------------------------
In one cell (span pair) the basis functions are cubics in the local (t_u, t_v), so every entry of
the normal matrix sum_i w_i B_a B_b restricted to the cell is a fixed linear combination of the
cell's moments M[p, q] = sum_i w_i t_u^p t_v^q (p, q = 0..6), and every right-hand-side entry
one of V[p, q] = sum_i w_i y_i t_u^p t_v^q (p, q = 0..3). :class:`SplineMoments` holds them per
cell (65 numbers a cell, about the size of the normal matrix's band), so a point costs 65
multiply-adds into one cell (instead of the 136 products of its 16 basis values) and partials add
elementwise; :func:`normal_equations` turns the total into the normal matrix once per pass. With
the unknowns numbered theta-fastest (k = i_z m_theta + i_theta) the matrix is banded, 4 m_theta - 1
sub-diagonals including the periodic wrap, and is kept in LAPACK band storage. The penalty of the
paper's eq. 4 (squared second differences of the control points, cyclic around theta, open along
z, :func:`penalty_matrix`) is added in :func:`solve_penalised`, which solves
(A + n lambda / (m_u m_v) P) q = b by banded Cholesky.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.polynomial import polynomial as P

from furnace_wall.tasks._jit import ngjit, ngjit_inline
from furnace_wall.tasks.kinds import CONE, CYLINDER
from furnace_wall.tasks.kinds import KIND_CODES as _KIND
from furnace_wall.tasks.kinds import KIND_PARAMS as _PARAM_ORDER
from furnace_wall.tasks.profile import Segment

TWO_PI = 2.0 * math.pi
#: points per block of the fused difference kernels (L1-resident buffers: the surfaces of a
#: block first, then the divisions and square roots in a short loop whose iterations overlap;
#: at the end of the long evaluation loop their latency was a third of its time)
DIFF_BLOCK = 256
#: highest power of a local coordinate in the cell moments (products of two cubics)
MOMENT_ORDER = 7
#: the uniform cubic B-spline's four pieces in a span, rows k = 0..3, columns t^0..t^3
THETA_COEF = np.array(
    [[1.0, -3.0, 3.0, -1.0], [4.0, 0.0, -6.0, 3.0], [1.0, 3.0, 3.0, -3.0], [0.0, 0.0, 0.0, 1.0]]
) / 6.0


@dataclass(frozen=True, slots=True)
class SplineGrid:
    """Knot grid of one bicubic surface: periodic uniform in theta, clamped uniform in z.

    Parameters
    ----------
    n_theta : int
        Spans (= control points) around the circumference, >= 4.
    n_z : int
        Spans along z over [z_min, z_max], >= 1 (``n_z + 3`` control points).
    z_min, z_max : float
        The clamped end knots (metres along the axis).
    """

    n_theta: int
    n_z: int
    z_min: float
    z_max: float

    def __post_init__(self) -> None:
        if int(self.n_theta) != self.n_theta or self.n_theta < 4:
            raise ValueError(f"n_theta must be a whole number >= 4, got {self.n_theta!r}")
        if int(self.n_z) != self.n_z or self.n_z < 1:
            raise ValueError(f"n_z must be a whole number >= 1, got {self.n_z!r}")
        if not (math.isfinite(self.z_min) and math.isfinite(self.z_max)
                and self.z_max > self.z_min):
            raise ValueError(f"spline z range [{self.z_min}, {self.z_max}] is empty")

    @property
    def m_theta(self) -> int:
        """Control points around."""
        return int(self.n_theta)

    @property
    def m_z(self) -> int:
        """Control points along z."""
        return int(self.n_z) + 3

    @property
    def n_control(self) -> int:
        """All control points (unknowns)."""
        return self.m_theta * self.m_z

    @property
    def h_theta_rad(self) -> float:
        """Knot spacing around (radians)."""
        return TWO_PI / self.n_theta

    @property
    def h_z_m(self) -> float:
        """Knot spacing along z (metres)."""
        return (self.z_max - self.z_min) / self.n_z

    def knots_theta(self) -> np.ndarray:
        """The distinct periodic knots 0, h, ..., 2 pi (radians)."""
        return np.arange(self.n_theta + 1) * self.h_theta_rad

    def knots_z(self) -> np.ndarray:
        """The clamped knot vector: z_min four times, the interior knots, z_max four times."""
        inner = self.z_min + np.arange(1, self.n_z) * self.h_z_m
        return np.concatenate([[self.z_min] * 4, inner, [self.z_max] * 4])

    def z_coefficients(self) -> np.ndarray:
        """(n_z, 4, 4) array: basis k of span s is sum_p c[s, k, p] t^p, t local in [0, 1]."""
        return _clamped_coefficients(int(self.n_z))

    def to_dict(self) -> dict[str, object]:
        """JSON-compatible form with the explicit knots."""
        return {"n_theta": int(self.n_theta), "n_z": int(self.n_z),
                "z_min": float(self.z_min), "z_max": float(self.z_max),
                "knots_theta_rad": [float(v) for v in self.knots_theta()],
                "knots_z_m": [float(v) for v in self.knots_z()]}

    @classmethod
    def from_dict(cls, d: dict[str, object]) -> SplineGrid:
        """Inverse of :meth:`to_dict`; the knots, if given, must be the uniform ones."""
        grid = cls(int(d["n_theta"]), int(d["n_z"]),  # type: ignore[call-overload]
                   float(d["z_min"]), float(d["z_max"]))  # type: ignore[arg-type]
        for key, knots in (("knots_theta_rad", grid.knots_theta()), ("knots_z_m", grid.knots_z())):
            if key in d and not np.allclose(np.asarray(d[key], dtype=float), knots,
                                            rtol=0, atol=1e-9):
                raise ValueError(f"{key} are not the uniform knots of this grid")
        return grid


@functools.lru_cache(maxsize=64)
def _clamped_coefficients(n_spans: int) -> np.ndarray:
    """Power-basis coefficients of the clamped uniform cubic B-spline pieces (knot units)."""
    knots = np.concatenate([[0.0] * 3, np.arange(n_spans + 1, dtype=float), [float(n_spans)] * 3])
    out = np.zeros((n_spans, 4, 4))
    for s in range(n_spans):
        j = s + 3  # knots[j] <= x < knots[j + 1]; x = s + t
        # Cox-de Boor with polynomials in t: N[i] for the active functions j-deg .. j
        basis = {j: np.array([1.0])}
        for deg in range(1, 4):
            nxt: dict[int, np.ndarray] = {}
            for i in range(j - deg, j + 1):
                acc = np.zeros(1)
                if i in basis:
                    den = knots[i + deg] - knots[i]
                    if den > 0:
                        acc = P.polyadd(acc, P.polymul([s - knots[i], 1.0], basis[i]) / den)
                if i + 1 in basis:
                    den = knots[i + deg + 1] - knots[i + 1]
                    if den > 0:
                        acc = P.polyadd(acc, P.polymul([knots[i + deg + 1] - s, -1.0],
                                                       basis[i + 1]) / den)
                nxt[i] = acc
            basis = nxt
        for k in range(4):
            c = basis[j - 3 + k]
            out[s, k, :c.size] = c
    out.setflags(write=False)
    return out


@dataclass(slots=True)
class SplineMoments:
    """One chunk's (or a sum of chunks') share of a surface's weighted normal equations.

    ``m[s_u, s_v, p, q]`` = sum w t_u^p t_v^q and ``v[s_u, s_v, p, q]`` = sum w y t_u^p t_v^q over
    the points of cell (s_u, s_v); ``sum_w``, ``sum_wyy`` (= sum w y^2) and ``count`` (points
    used) over all of them. Add two with ``+``.
    """

    m: np.ndarray
    v: np.ndarray
    sum_w: float = 0.0
    sum_wyy: float = 0.0
    count: int = 0

    @classmethod
    def zeros(cls, grid: SplineGrid) -> SplineMoments:
        """Empty moments for a grid."""
        return cls(np.zeros((grid.n_theta, grid.n_z, MOMENT_ORDER, MOMENT_ORDER)),
                   np.zeros((grid.n_theta, grid.n_z, 4, 4)))

    def __add__(self, other: SplineMoments) -> SplineMoments:
        if self.m.shape != other.m.shape:
            raise ValueError(f"moments of grids {self.m.shape[:2]} and {other.m.shape[:2]} differ")
        return SplineMoments(self.m + other.m, self.v + other.v, self.sum_w + other.sum_w,
                             self.sum_wyy + other.sum_wyy, self.count + other.count)


@dataclass(slots=True)
class NormalEquations:
    """The data term's normal equations A q = b, A in LAPACK lower band storage.

    Unknown k = i_z * m_theta + i_theta (theta fastest: with the periodic wrap A is banded with
    ``kd`` = 4 m_theta - 1 sub-diagonals); ``ab[d, k] = A[k + d, k]``.
    """

    ab: np.ndarray
    b: np.ndarray

    @property
    def kd(self) -> int:
        """Sub-diagonals stored."""
        return self.ab.shape[0] - 1

    def dense(self) -> np.ndarray:
        """A as a dense symmetric matrix (tests, small problems)."""
        n = self.b.size
        a = np.zeros((n, n))
        for d in range(self.ab.shape[0]):
            idx = np.arange(n - d)
            a[idx + d, idx] = self.ab[d, :n - d]
            a[idx, idx + d] = self.ab[d, :n - d]
        return a


def band_width(grid: SplineGrid) -> int:
    """Sub-diagonals of the normal matrix in the theta-fastest numbering."""
    return min(4 * grid.m_theta - 1, grid.n_control - 1)


def control_from_vector(grid: SplineGrid, x: np.ndarray) -> np.ndarray:
    """Unknowns (theta-fastest) to ``ctrl[i_theta, i_z]``."""
    return np.ascontiguousarray(np.asarray(x, dtype=np.float64).reshape(grid.m_z, grid.m_theta).T)


def vector_from_control(grid: SplineGrid, ctrl: np.ndarray) -> np.ndarray:
    """``ctrl[i_theta, i_z]`` to the unknowns (theta-fastest)."""
    return np.ascontiguousarray(np.asarray(ctrl, dtype=np.float64).T).reshape(-1)


# ---------------------------------------------------------------------------------------------
# point-level helpers, inlined (numba IR level) into the fused pass kernels of bspline.py and
# robust.py and into the kernels below; as separate LLVM functions they cost twice the time


@ngjit_inline
def _span_theta(theta, n_u, inv_h):  # pragma: no cover - compiled
    """(span, local t) of an angle in radians, periodic."""
    u = theta * inv_h
    f = math.floor(u)
    t = u - f
    s = int(f)
    if s < 0 or s >= n_u:
        s = s % n_u
    return s, t


@ngjit_inline
def _span_z(z, z0, inv_h, n_v):  # pragma: no cover - compiled
    """(span, local t) of a height, span clamped to the end spans (t then outside [0, 1])."""
    v = (z - z0) * inv_h
    f = math.floor(v)
    if f < 0.0:
        s = 0
    elif f > n_v - 1:
        s = n_v - 1
    else:
        s = int(f)
    return s, v - s


@ngjit_inline
def _theta_basis(t):  # pragma: no cover - compiled
    """The four uniform cubic weights and their t-derivatives."""
    t2 = t * t
    t3 = t2 * t
    s = 1.0 / 6.0
    b0 = (1.0 - 3.0 * t + 3.0 * t2 - t3) * s
    b1 = (4.0 - 6.0 * t2 + 3.0 * t3) * s
    b2 = (1.0 + 3.0 * t + 3.0 * t2 - 3.0 * t3) * s
    b3 = t3 * s
    d0 = (-3.0 + 6.0 * t - 3.0 * t2) * s
    d1 = (-12.0 * t + 9.0 * t2) * s
    d2 = (3.0 + 6.0 * t - 9.0 * t2) * s
    d3 = 3.0 * t2 * s
    return b0, b1, b2, b3, d0, d1, d2, d3


@ngjit_inline
def _surface_at(ctrl, cz, n_u, inv_hu, z0, inv_hv, n_v, theta, z):  # pragma: no cover
    """S, dS/dtheta, dS/dz of one surface at one point (NaN in, NaN out)."""
    if not (math.isfinite(theta) and math.isfinite(z)):
        return math.nan, math.nan, math.nan
    su, tu = _span_theta(theta, n_u, inv_hu)
    sv, tv = _span_z(z, z0, inv_hv, n_v)
    b0, b1, b2, b3, d0, d1, d2, d3 = _theta_basis(tu)
    i0 = su - 1
    if i0 < 0:
        i0 += n_u
    i2 = su + 1
    if i2 >= n_u:
        i2 -= n_u
    i3 = i2 + 1
    if i3 >= n_u:
        i3 -= n_u
    val = 0.0
    dth = 0.0
    dz = 0.0
    for k in range(4):
        c0 = cz[sv, k, 0]
        c1 = cz[sv, k, 1]
        c2 = cz[sv, k, 2]
        c3 = cz[sv, k, 3]
        bk = c0 + tv * (c1 + tv * (c2 + tv * c3))
        ek = c1 + tv * (2.0 * c2 + 3.0 * tv * c3)
        j = sv + k
        p0 = ctrl[i0, j]
        p1 = ctrl[su, j]
        p2 = ctrl[i2, j]
        p3 = ctrl[i3, j]
        g = b0 * p0 + b1 * p1 + b2 * p2 + b3 * p3
        val += bk * g
        dth += bk * (d0 * p0 + d1 * p1 + d2 * p2 + d3 * p3)
        dz += ek * g
    return val, dth * inv_hu, dz * inv_hv


@ngjit_inline
def _cell_basis(cz, n_u, su, tu, sv, tv):  # pragma: no cover - compiled
    """Value weights of a point in cell (su, sv): theta rows i0..i3 and the 8 weights."""
    t2 = tu * tu
    t3 = t2 * tu
    s = 1.0 / 6.0
    b0 = (1.0 - 3.0 * tu + 3.0 * t2 - t3) * s
    b1 = (4.0 - 6.0 * t2 + 3.0 * t3) * s
    b2 = (1.0 + 3.0 * tu + 3.0 * t2 - 3.0 * t3) * s
    b3 = t3 * s
    c = cz[sv]
    c0 = c[0, 0] + tv * (c[0, 1] + tv * (c[0, 2] + tv * c[0, 3]))
    c1 = c[1, 0] + tv * (c[1, 1] + tv * (c[1, 2] + tv * c[1, 3]))
    c2 = c[2, 0] + tv * (c[2, 1] + tv * (c[2, 2] + tv * c[2, 3]))
    c3 = c[3, 0] + tv * (c[3, 1] + tv * (c[3, 2] + tv * c[3, 3]))
    i0 = su - 1
    if i0 < 0:
        i0 += n_u
    i2 = su + 1
    if i2 >= n_u:
        i2 -= n_u
    i3 = i2 + 1
    if i3 >= n_u:
        i3 -= n_u
    return i0, su, i2, i3, b0, b1, b2, b3, c0, c1, c2, c3


@ngjit_inline
def _contract(ctrl, i0, i1, i2, i3, sv, b0, b1, b2, b3, c0, c1, c2, c3):  # pragma: no cover
    """S at a point from its :func:`_cell_basis` weights."""
    r0 = c0 * ctrl[i0, sv] + c1 * ctrl[i0, sv + 1] + c2 * ctrl[i0, sv + 2] + c3 * ctrl[i0, sv + 3]
    r1 = c0 * ctrl[i1, sv] + c1 * ctrl[i1, sv + 1] + c2 * ctrl[i1, sv + 2] + c3 * ctrl[i1, sv + 3]
    r2 = c0 * ctrl[i2, sv] + c1 * ctrl[i2, sv + 1] + c2 * ctrl[i2, sv + 2] + c3 * ctrl[i2, sv + 3]
    r3 = c0 * ctrl[i3, sv] + c1 * ctrl[i3, sv + 1] + c2 * ctrl[i3, sv + 2] + c3 * ctrl[i3, sv + 3]
    return b0 * r0 + b1 * r1 + b2 * r2 + b3 * r3


@ngjit_inline
def _add_moments(m, v, su, sv, tu, tv, w, wy):  # pragma: no cover - compiled
    """Add one point's w t_u^p t_v^q (p, q <= 6) and w y t_u^p t_v^q (p, q <= 3) to its cell."""
    v2 = tv * tv
    v3 = v2 * tv
    v4 = v2 * v2
    v5 = v4 * tv
    v6 = v3 * v3
    c = m[su, sv]
    a = w
    for p in range(MOMENT_ORDER):
        c[p, 0] += a
        c[p, 1] += a * tv
        c[p, 2] += a * v2
        c[p, 3] += a * v3
        c[p, 4] += a * v4
        c[p, 5] += a * v5
        c[p, 6] += a * v6
        a *= tu
    cv = v[su, sv]
    a = wy
    for p in range(4):
        cv[p, 0] += a
        cv[p, 1] += a * tv
        cv[p, 2] += a * v2
        cv[p, 3] += a * v3
        a *= tu


@ngjit_inline
def _cell_at(coef, n_u, inv_hu, z0, inv_hv, n_v, theta, z):  # pragma: no cover - compiled
    """S, dS/dtheta, dS/dz at one point from :func:`cell_coefficients` (NaN in, NaN out)."""
    if not (math.isfinite(theta) and math.isfinite(z)):
        return math.nan, math.nan, math.nan
    su, tu = _span_theta(theta, n_u, inv_hu)
    sv, tv = _span_z(z, z0, inv_hv, n_v)
    a = coef[su, sv]
    r0 = a[0, 0] + tv * (a[0, 1] + tv * (a[0, 2] + tv * a[0, 3]))
    r1 = a[1, 0] + tv * (a[1, 1] + tv * (a[1, 2] + tv * a[1, 3]))
    r2 = a[2, 0] + tv * (a[2, 1] + tv * (a[2, 2] + tv * a[2, 3]))
    r3 = a[3, 0] + tv * (a[3, 1] + tv * (a[3, 2] + tv * a[3, 3]))
    e0 = a[0, 1] + tv * (2.0 * a[0, 2] + 3.0 * tv * a[0, 3])
    e1 = a[1, 1] + tv * (2.0 * a[1, 2] + 3.0 * tv * a[1, 3])
    e2 = a[2, 1] + tv * (2.0 * a[2, 2] + 3.0 * tv * a[2, 3])
    e3 = a[3, 1] + tv * (2.0 * a[3, 2] + 3.0 * tv * a[3, 3])
    val = r0 + tu * (r1 + tu * (r2 + tu * r3))
    d_u = r1 + tu * (2.0 * r2 + 3.0 * tu * r3)
    d_v = e0 + tu * (e1 + tu * (e2 + tu * e3))
    return val, d_u * inv_hu, d_v * inv_hv


def cell_coefficients(grid: SplineGrid, ctrl: np.ndarray) -> np.ndarray:
    """Each cell's bicubic in power form: ``A[s_u, s_v, p, q]`` with S = sum A t_u^p t_v^q.

    Parameters
    ----------
    grid : SplineGrid
    ctrl : (m_theta, m_z) array
        Control points ``ctrl[i_theta, i_z]`` (metres).

    Returns
    -------
    (n_theta, n_z, 4, 4) float64 array; t_u, t_v are the local coordinates of
    :func:`evaluate_spline` (outside [0, 1] past the z ends: the end cells' polynomials).
    """
    ctrl = np.asarray(ctrl, dtype=np.float64)
    if ctrl.shape != (grid.m_theta, grid.m_z):
        raise ValueError(f"control points of shape {ctrl.shape} for a grid of "
                         f"{(grid.m_theta, grid.m_z)}")
    iu = (np.arange(grid.n_theta)[:, None] + np.arange(-1, 3)) % grid.n_theta
    iv = np.arange(grid.n_z)[:, None] + np.arange(4)
    block = ctrl[iu[:, None, :, None], iv[None, :, None, :]]   # (n_u, n_v, 4, 4)
    return np.ascontiguousarray(np.einsum("ap,uvab,vbq->uvpq", THETA_COEF, block,
                                          grid.z_coefficients()))


# ---------------------------------------------------------------------------------------------
# array kernels and their wrappers


@ngjit
def _accumulate(theta, z, y, w, n_u, inv_hu, z0, inv_hv, n_v, m, v):  # pragma: no cover
    sum_w = 0.0
    sum_wyy = 0.0
    count = 0
    for i in range(theta.size):
        wi = w[i]
        yi = y[i]
        if not (math.isfinite(theta[i]) and math.isfinite(z[i]) and math.isfinite(yi)) \
                or not wi > 0.0:
            continue
        su, tu = _span_theta(theta[i], n_u, inv_hu)
        sv, tv = _span_z(z[i], z0, inv_hv, n_v)
        _add_moments(m, v, su, sv, tu, tv, wi, wi * yi)
        sum_w += wi
        sum_wyy += wi * yi * yi
        count += 1
    return sum_w, sum_wyy, count


def accumulate_moments(grid: SplineGrid, theta_rad: np.ndarray, z_m: np.ndarray,
                       y_m: np.ndarray, weights: np.ndarray | None = None) -> SplineMoments:
    """Moments of the weighted least-squares fit of S to y over a chunk of points.

    Parameters
    ----------
    grid : SplineGrid
        The surface's knots.
    theta_rad, z_m, y_m : 1-D arrays of equal length
        Point angles (radians), heights (metres) and the values to fit (metres).
    weights : 1-D array, optional
        Non-negative weights (default 1); points with weight 0 or a non-finite coordinate are
        skipped.

    Returns
    -------
    SplineMoments
    """
    theta, z, y = (np.ascontiguousarray(a, dtype=np.float64) for a in (theta_rad, z_m, y_m))
    if theta.ndim != 1 or theta.shape != z.shape or theta.shape != y.shape:
        raise ValueError(f"point arrays must be 1-D of equal length, got {theta.shape}, "
                         f"{z.shape}, {y.shape}")
    w = np.ones_like(theta) if weights is None else np.ascontiguousarray(weights, np.float64)
    if w.shape != theta.shape:
        raise ValueError(f"weights have shape {w.shape}, points {theta.shape}")
    out = SplineMoments.zeros(grid)
    out.sum_w, out.sum_wyy, out.count = _accumulate(
        theta, z, y, w, grid.n_theta, 1.0 / grid.h_theta_rad, grid.z_min, 1.0 / grid.h_z_m,
        grid.n_z, out.m, out.v)
    return out


@ngjit
def _normal_band(m, v, cu, cz, n_u, n_v, ab, b_out):  # pragma: no cover - compiled
    order = m.shape[2]
    # products of two theta pieces as polynomials in t: pu[a, c, P]
    pu = np.zeros((4, 4, order))
    for a in range(4):
        for c in range(4):
            for p1 in range(4):
                for p2 in range(4):
                    pu[a, c, p1 + p2] += cu[a, p1] * cu[c, p2]
    pv = np.zeros((4, 4, order))
    g = np.empty((4, 4, order))
    for sv in range(n_v):
        pv[:] = 0.0
        for b in range(4):
            for d in range(4):
                for q1 in range(4):
                    for q2 in range(4):
                        pv[b, d, q1 + q2] += cz[sv, b, q1] * cz[sv, d, q2]
        for su in range(n_u):
            cell = m[su, sv]
            for a in range(4):
                for c in range(4):
                    for q in range(order):
                        acc = 0.0
                        for p in range(order):
                            acc += pu[a, c, p] * cell[p, q]
                        g[a, c, q] = acc
            cvv = v[su, sv]
            for a in range(4):
                iu = (su - 1 + a) % n_u
                for b in range(4):
                    row = (sv + b) * n_u + iu
                    for c in range(4):
                        ju = (su - 1 + c) % n_u
                        for d in range(4):
                            col = (sv + d) * n_u + ju
                            if row < col:
                                continue
                            acc = 0.0
                            for q in range(order):
                                acc += g[a, c, q] * pv[b, d, q]
                            ab[row - col, col] += acc
                    acc = 0.0
                    for p in range(4):
                        for q in range(4):
                            acc += cu[a, p] * cz[sv, b, q] * cvv[p, q]
                    b_out[row] += acc


def normal_equations(grid: SplineGrid, moments: SplineMoments) -> NormalEquations:
    """The normal equations A = sum w B B^T, b = sum w y B of the data term, from moments."""
    if moments.m.shape[:2] != (grid.n_theta, grid.n_z):
        raise ValueError(f"moments of a {moments.m.shape[:2]} grid for a "
                         f"{(grid.n_theta, grid.n_z)} grid")
    n = grid.n_control
    ab = np.zeros((band_width(grid) + 1, n))
    b = np.zeros(n)
    _normal_band(moments.m, moments.v, THETA_COEF, grid.z_coefficients(), grid.n_theta,
                 grid.n_z, ab, b)
    return NormalEquations(ab, b)


def second_difference_matrix(m: int, periodic: bool) -> np.ndarray:
    """Rows q_{i-1} - 2 q_i + q_{i+1}: m cyclic rows, or m - 2 rows when not periodic."""
    if periodic:
        d = np.zeros((m, m))
        for i in range(m):
            d[i, (i - 1) % m] += 1.0
            d[i, i] -= 2.0
            d[i, (i + 1) % m] += 1.0
        return d
    d = np.zeros((max(m - 2, 0), m))
    for i in range(m - 2):
        d[i, i:i + 3] = (1.0, -2.0, 1.0)
    return d


def penalty_matrix(grid: SplineGrid) -> np.ndarray:
    """Dense P (theta-fastest unknowns) with q^T P q = the sum of squared second differences of
    the control points of eq. 4: cyclic around theta (m_theta per column), open along z."""
    du = second_difference_matrix(grid.m_theta, True)
    dv = second_difference_matrix(grid.m_z, False)
    return np.kron(np.eye(grid.m_z), du.T @ du) + np.kron(dv.T @ dv, np.eye(grid.m_theta))


@ngjit
def _add_penalty_band(ab, pu, pv, m_u, m_v, weight):  # pragma: no cover - compiled
    for iv in range(m_v):
        for iu in range(m_u):
            row = iv * m_u + iu
            for ju in range(m_u):
                if pu[iu, ju] != 0.0:
                    col = iv * m_u + ju
                    if row >= col:
                        ab[row - col, col] += weight * pu[iu, ju]
            for jv in range(m_v):
                if pv[iv, jv] != 0.0:
                    col = jv * m_u + iu
                    if row >= col:
                        ab[row - col, col] += weight * pv[iv, jv]


def penalty_weight(grid: SplineGrid, n_points: float, lam: float) -> float:
    """The eq. 4 factor n lambda / (m_u m_v)."""
    return float(n_points) * float(lam) / (grid.m_theta * grid.m_z)


def solve_penalised(grid: SplineGrid, ne: NormalEquations, n_points: float, lam: float,
                    prior: np.ndarray | None = None) -> np.ndarray:
    """Control points minimising the data term plus n lambda / (m_u m_v) times the penalty.

    Solved by banded Cholesky (:func:`solve_band_cholesky`, single-threaded numba: LAPACK's
    ``pbsv`` through a multi-threaded OpenBLAS is far slower on a busy machine, as its
    threads wait for each other).

    Parameters
    ----------
    grid : SplineGrid
    ne : NormalEquations
        Of the data term (:func:`normal_equations`).
    n_points : float
        The n of eq. 4 (points, or the sum of weights).
    lam : float
        lambda of eq. 4.
    prior : (m_theta, m_z) array, optional
        Used only when the penalised system is singular (no data to fix the penalty's null
        space, control points constant around and linear along z): a ridge of 1e-9 of the mean
        data diagonal towards it is added; returned as is when there are no points at all.

    Returns
    -------
    (m_theta, m_z) float64 array of control points.
    """
    du = second_difference_matrix(grid.m_theta, True)
    dv = second_difference_matrix(grid.m_z, False)
    ab = ne.ab.copy()
    _add_penalty_band(ab, du.T @ du, dv.T @ dv, grid.m_theta, grid.m_z,
                      penalty_weight(grid, n_points, lam))
    if n_points > 0:
        x = solve_band_cholesky(ab, ne.b)
        if x is not None and np.all(np.isfinite(x)):
            return control_from_vector(grid, x)
    if prior is None:
        raise np.linalg.LinAlgError("penalised spline system is singular and no prior is given")
    if not n_points > 0:
        return np.array(prior, dtype=np.float64, copy=True)
    ridge = 1e-9 * max(float(np.mean(ne.ab[0])), 1e-300)
    ab[0] += ridge
    x = solve_band_cholesky(ab, ne.b + ridge * vector_from_control(grid, prior))
    if x is None:
        raise np.linalg.LinAlgError("penalised spline system is singular even with a ridge")
    return control_from_vector(grid, x)


@ngjit
def _band_cholesky_solve(lt, x):  # pragma: no cover - compiled
    """In place: ``lt[j, d]`` = A[j + d, j] becomes L[j + d, j] (A = L L^T), ``x`` the
    solution; False (and garbage) when A is not positive definite."""
    n, w = lt.shape
    kd = w - 1
    for j in range(n):
        d = lt[j, 0]
        if not d > 0.0:
            return False
        d = math.sqrt(d)
        lt[j, 0] = d
        m = min(kd, n - 1 - j)
        inv = 1.0 / d
        for i in range(1, m + 1):
            lt[j, i] *= inv
        for k in range(1, m + 1):
            lk = lt[j, k]
            if lk == 0.0:
                continue
            row = lt[j + k]
            for i in range(k, m + 1):
                row[i - k] -= lt[j, i] * lk
    for j in range(n):           # L y = b
        yj = x[j] / lt[j, 0]
        x[j] = yj
        m = min(kd, n - 1 - j)
        for i in range(1, m + 1):
            x[j + i] -= lt[j, i] * yj
    for j in range(n - 1, -1, -1):   # L^T x = y
        m = min(kd, n - 1 - j)
        acc = x[j]
        for i in range(1, m + 1):
            acc -= lt[j, i] * x[j + i]
        x[j] = acc / lt[j, 0]
    return True


def solve_band_cholesky(ab: np.ndarray, b: np.ndarray) -> np.ndarray | None:
    """Solve A x = b, A symmetric positive definite in LAPACK lower band storage
    (``ab[d, k] = A[k + d, k]``), by Cholesky; None when A is not positive definite.

    Parameters
    ----------
    ab : (kd + 1, n) float64 array
        The lower band of A (not modified).
    b : (n,) float64 array
        Right-hand side.

    Returns
    -------
    (n,) float64 array, or None.
    """
    ab = np.asarray(ab, dtype=np.float64)
    if ab.ndim != 2 or b.shape != (ab.shape[1],):
        raise ValueError(f"band of shape {ab.shape} for a right-hand side of shape {b.shape}")
    lt = np.array(ab.T, dtype=np.float64, order="C", copy=True)
    x = np.array(b, dtype=np.float64, copy=True)
    return x if _band_cholesky_solve(lt, x) else None


@ngjit
def _band_quadratic(ab, x):  # pragma: no cover - compiled
    n = x.size
    acc = 0.0
    for j in range(n):
        acc += ab[0, j] * x[j] * x[j]
    for d in range(1, ab.shape[0]):
        for j in range(n - d):
            acc += 2.0 * ab[d, j] * x[j + d] * x[j]
    return acc


def residual_sum_squares(grid: SplineGrid, ne: NormalEquations, moments: SplineMoments,
                         ctrl: np.ndarray) -> float:
    """sum w (y - S)^2 of the data term at ``ctrl``: sum w y^2 - 2 q.b + q.A q (metres^2)."""
    x = vector_from_control(grid, ctrl)
    rss = moments.sum_wyy - 2.0 * float(np.dot(x, ne.b)) + _band_quadratic(ne.ab, x)
    return max(rss, 0.0)


def fit_profile_control(grid: SplineGrid, z_m: np.ndarray, r_m: np.ndarray) -> np.ndarray:
    """Control points of the theta-constant surface closest (least squares) to r(z) samples."""
    z = np.asarray(z_m, dtype=np.float64)
    r = np.asarray(r_m, dtype=np.float64)
    cz = grid.z_coefficients()
    sv = np.clip(np.floor((z - grid.z_min) / grid.h_z_m), 0, grid.n_z - 1).astype(np.int64)
    tv = (z - grid.z_min) / grid.h_z_m - sv
    design = np.zeros((z.size, grid.m_z))
    for k in range(4):
        c = cz[sv, k]
        design[np.arange(z.size), sv + k] = c[:, 0] + tv * (c[:, 1] + tv * (c[:, 2] + tv * c[:, 3]))
    col, *_ = np.linalg.lstsq(design, r, rcond=None)
    return np.repeat(col[None, :], grid.m_theta, axis=0)


@ngjit
def _evaluate(theta, z, ctrl, cz, n_u, inv_hu, z0, inv_hv, n_v, r_out, dt_out,
              dz_out):  # pragma: no cover - compiled
    for i in range(theta.size):
        r_out[i], dt_out[i], dz_out[i] = _surface_at(ctrl, cz, n_u, inv_hu, z0, inv_hv, n_v,
                                                     theta[i], z[i])


def evaluate_spline(grid: SplineGrid, ctrl: np.ndarray, theta_rad: np.ndarray,
                    z_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """S (metres), dS/dtheta (metres per radian), dS/dz (unitless) of one surface.

    ``theta_rad`` and ``z_m`` broadcast; any angle is accepted (periodic), heights outside the
    grid extend the end spans; NaN in gives NaN out.
    """
    ctrl = np.ascontiguousarray(ctrl, dtype=np.float64)
    if ctrl.shape != (grid.m_theta, grid.m_z):
        raise ValueError(f"control points of shape {ctrl.shape} for a grid of "
                         f"{(grid.m_theta, grid.m_z)}")
    theta, z = np.broadcast_arrays(np.asarray(theta_rad, dtype=np.float64),
                                   np.asarray(z_m, dtype=np.float64))
    shape = theta.shape
    t = np.ascontiguousarray(theta).reshape(-1)
    zz = np.ascontiguousarray(z).reshape(-1)
    out = [np.empty(t.size) for _ in range(3)]
    _evaluate(t, zz, ctrl, grid.z_coefficients(), grid.n_theta, 1.0 / grid.h_theta_rad,
              grid.z_min, 1.0 / grid.h_z_m, grid.n_z, *out)
    return out[0].reshape(shape), out[1].reshape(shape), out[2].reshape(shape)


# ---------------------------------------------------------------------------------------------
# radius profiles as a table the pass kernels evaluate per point

#: columns of a profile table row (one row per segment, bottom to top)
PROFILE_COLUMNS = ("kind", "z_min", "z_max", "p0", "p1", "p2", "p3", "lin_c0", "lin_c1", "lin_z0")


def profile_table(segments: Sequence[Segment],
                  linear: Sequence[tuple[float, float, float]] | None = None) -> np.ndarray:
    """Encode segments (bottom to top) as a ``PROFILE_COLUMNS`` table.

    Row k evaluates to ``Segment.radius`` of segment k plus ``lin_c0 + lin_c1 (z - lin_z0)``
    (``linear[k]`` = (c0, c1, z0), default 0); a height uses the row ``segment_index`` gives.
    """
    if len(segments) == 0:
        raise ValueError("no segments")
    tab = np.zeros((len(segments), len(PROFILE_COLUMNS)))
    for k, seg in enumerate(segments):
        if k and seg.z_min < segments[k - 1].z_min:
            raise ValueError("segments are not ordered bottom to top")
        tab[k, 0] = _KIND[seg.type]
        tab[k, 1] = seg.z_min
        tab[k, 2] = seg.z_max
        for j, name in enumerate(_PARAM_ORDER[seg.type]):
            tab[k, 3 + j] = float(seg.params[name])
        if linear is not None:
            tab[k, 7:10] = linear[k]
    return tab


@ngjit_inline
def _profile_at(tab, z):  # pragma: no cover - compiled
    """R(z) and dR/dz of a profile table (``furnace_wall.tasks.profile`` formulas, ``segment_index`` rows)."""
    k = 0
    last = tab.shape[0] - 1
    while k < last and z >= tab[k, 2]:
        k += 1
    row = tab[k]
    kind = row[0]
    if kind == CYLINDER:
        rad = row[3]
        slope = 0.0
    elif kind == CONE:
        slope = (row[4] - row[3]) / (row[2] - row[1])
        rad = row[3] + slope * (z - row[1])
    else:
        a = row[5]
        lim = a * (1.0 - 1e-9)
        dz = z - row[3]
        if dz > lim:
            dz = lim
        elif dz < -lim:
            dz = -lim
        root = math.sqrt(a * a - dz * dz)
        rad = row[4] + row[6] * root
        slope = -row[6] * dz / root
    return rad + row[7] + row[8] * (z - row[9]), slope + row[8]


@ngjit
def _profile_many(tab, z, r_out, d_out):  # pragma: no cover - compiled
    for i in range(z.size):
        r_out[i], d_out[i] = _profile_at(tab, z[i])


def evaluate_profile_table(tab: np.ndarray, z_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R (metres) and dR/dz (unitless) of a :func:`profile_table` at heights ``z_m``."""
    z = np.asarray(z_m, dtype=np.float64)
    flat = np.ascontiguousarray(z).reshape(-1)
    r = np.empty(flat.size)
    d = np.empty(flat.size)
    _profile_many(np.ascontiguousarray(tab, dtype=np.float64), flat, r, d)
    return r.reshape(z.shape), d.reshape(z.shape)
