"""The ``bspline`` reference surface: one bicubic B-spline r = S(theta, z) per segmented region.

The paper's method (the paper's section 3.3, eq. 4), in cylindrical coordinates about the map
axis (``furnace_wall.tasks.frame``):

- **Regions.** One surface per profile segment (``furnace_wall.tasks.profile``: cylinder, cone, torus), over
  the segment's z range, as the paper segments the unrolled wall into regions: a single spline
  stretched across a cylinder-cone kink smooths it away and leaves centimetre residuals along it
  that read as deterioration. A point belongs to the region ``furnace_wall.tasks.profile.segment_index`` gives
  (the end regions take the points below and above the profile), and is evaluated on that
  region's surface, its end polynomials extended past the region's z range.
- **Surface.** Bicubic B-spline, periodic and uniform in theta (no seam at 0 / 2 pi: value and
  derivatives are continuous there), clamped and uniform in z (``furnace_wall.tasks.surfaces.spline_basis``);
  default 8 x 8 knot spans per region (8 x 11 control points).
- **What is fitted: the radius.** The paper fits S(u, v) to the points p_i in space with
  (u_i, v_i) = (theta_i, zeta_i); here S is scalar and fits r_i at (theta_i, z_i), i.e.
  |S(u_i, v_i) - p_i| is measured along the ray from the axis. In cylindrical coordinates this
  radial form is the one that makes sense: the parameters are the point's own angle and height,
  only the radius is free, and the result is the reference radius R(theta, z) of the map.
- **Objective (eq. 4).** sum_i (S(theta_i, z_i) - r_i)^2 + n lambda / (m_u m_v) [sum of squared
  second differences of the control points around theta (cyclic, m_u terms per column) and
  along z (m_v - 2 per row)], lambda = 1e-4, n = the points of the region, m_u, m_v its control
  points. The penalty keeps the system determined where points are missing (a whole empty
  band); a region with no points at all keeps the spline closest to its initial segment.
- **Points.** A point is used when |r - R(z)| <= ``outlier_m`` (0.3 m) about the initial profile
  R(z) (inner structures, pipes and platforms are dropped).
- **Fit.** One pass of normal equations (linear least squares), solved per region by banded
  Cholesky (``spline_basis.solve_penalised``). The normal equations are sums over chunks of points
  (:class:`BSplineFit`, a ``ReducibleFit``), so a caller can stream the points; the pipeline
  fits in memory on its bounded sample of section points (``furnace_wall.pipeline.stages.fit``).
  One deviation, ``regate`` (default on): if the first pass dropped any point, a second pass
  applies the same gate about the first pass's surface instead of the initial profile. The
  gate about a surface of revolution cuts off the crests of a distortion larger than
  ``outlier_m`` (the paper's large distortion is 0.5 m on a 1.6 m radius), which the first
  pass fills from the flanks; the second sees the whole wall and still drops inner structures.
  With nothing dropped the fit is exactly the paper's single pass.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from furnace_wall.tasks._jit import ngjit, ngjit_inline
from furnace_wall.tasks.profile import Segment
from furnace_wall.tasks.surfaces.base import ReducibleFit, ReferenceSurface, flat_points
from furnace_wall.tasks.surfaces.spline_basis import (
    DIFF_BLOCK,
    SplineGrid,
    SplineMoments,
    _add_moments,
    _cell_at,
    _cell_basis,
    _contract,
    _profile_at,
    _span_theta,
    _span_z,
    cell_coefficients,
    fit_profile_control,
    normal_equations,
    profile_table,
    residual_sum_squares,
    solve_penalised,
)

#: the paper's defaults (section 4: 8 x 8 segments, lambda = 1e-4)
DEFAULT_SPANS = 8
DEFAULT_LAMBDA = 1e-4
DEFAULT_OUTLIER_M = 0.3


@dataclass(frozen=True, slots=True)
class BSplineRegion:
    """One region's fitted surface: knots, control points ``ctrl[i_theta, i_z]`` (metres of
    radius), the points used and their RMS residual (NaN without points)."""

    grid: SplineGrid
    ctrl: np.ndarray
    n_points: int
    rms_m: float

    def to_dict(self) -> dict[str, Any]:
        """JSON-compatible form (knots explicit, control points as nested lists)."""
        out: dict[str, Any] = self.grid.to_dict()
        out["control_m"] = np.asarray(self.ctrl, dtype=float).tolist()
        out["n_points"] = int(self.n_points)
        out["rms_m"] = None if not math.isfinite(self.rms_m) else float(self.rms_m)
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> BSplineRegion:
        """Inverse of :meth:`to_dict`."""
        grid = SplineGrid.from_dict(dict(d))
        ctrl = np.asarray(d["control_m"], dtype=np.float64)
        if ctrl.shape != (grid.m_theta, grid.m_z):
            raise ValueError(f"control points of shape {ctrl.shape} for a "
                             f"{(grid.m_theta, grid.m_z)} grid")
        rms = d.get("rms_m")
        return cls(grid, ctrl, int(d.get("n_points", 0)), math.nan if rms is None else float(rms))


class BSplineSurface(ReferenceSurface):
    """One periodic bicubic B-spline r = S(theta, z) per region (segment), bottom to top."""

    method = "bspline"

    def __init__(self, regions: Sequence[BSplineRegion],
                 settings: Mapping[str, Any] | None = None) -> None:
        items = sorted(regions, key=lambda g: g.grid.z_min)
        if not items:
            raise ValueError("no regions")
        n_u, n_v = items[0].grid.n_theta, items[0].grid.n_z
        if any((g.grid.n_theta, g.grid.n_z) != (n_u, n_v) for g in items):
            raise ValueError("all regions must have the same numbers of spans")
        self._regions = tuple(items)
        self._settings = dict(settings or {})
        self._z0 = np.array([g.grid.z_min for g in items])
        self._inv_hv = np.array([1.0 / g.grid.h_z_m for g in items])
        self._bounds = np.array([g.grid.z_max for g in items[:-1]])
        #: each region's cells in power form (``spline_basis.cell_coefficients``)
        self._coef = np.ascontiguousarray(np.stack([cell_coefficients(g.grid, g.ctrl)
                                                    for g in items]))

    @classmethod
    def fit(cls, theta_rad: np.ndarray, z_m: np.ndarray, r_m: np.ndarray,
            segments: Sequence[Segment], **params: Any) -> BSplineSurface:
        """Fit in memory (section points in the map frame); ``params`` as :meth:`reducible`."""
        return cls.reducible(segments, **params).fit_in_memory(
            np.asarray(theta_rad, dtype=np.float64), np.asarray(z_m, dtype=np.float64),
            np.asarray(r_m, dtype=np.float64))

    @classmethod
    def reducible(cls, segments: Sequence[Segment], *, n_theta_spans: int = DEFAULT_SPANS,
                  n_z_spans: int = DEFAULT_SPANS, lam: float = DEFAULT_LAMBDA,
                  outlier_m: float = DEFAULT_OUTLIER_M, regate: bool = True) -> BSplineFit:
        """The fit as passes of chunk sums, for the pipeline.

        Parameters
        ----------
        segments : sequence of Segment
            The initial profile (``furnace_wall.tasks.profile``); one region per segment.
        n_theta_spans, n_z_spans : int
            Knot spans per region around (>= 4) and along z (>= 1); the paper's 8 x 8.
        lam : float
            lambda of eq. 4.
        outlier_m : float
            Points farther than this (metres, radially) from the initial profile are not used.
        regate : bool
            Re-apply the gate about the first pass's surface when the first pass dropped
            points (see the module docstring).
        """
        return BSplineFit(segments, n_theta_spans=n_theta_spans, n_z_spans=n_z_spans, lam=lam,
                          outlier_m=outlier_m, regate=regate)

    def evaluate(self, theta_rad: np.ndarray, z_m: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """R (metres), dR/dtheta (metres per radian), dR/dz of the region each z falls in.

        ``theta_rad`` and ``z_m`` broadcast; NaN in gives NaN out.
        """
        t, zz, shape = flat_points(theta_rad, z_m)
        out = [np.empty(t.size) for _ in range(3)]
        g = self._regions[0].grid
        _evaluate_regions(t, zz, self._coef, g.n_theta, 1.0 / g.h_theta_rad, self._z0,
                          self._inv_hv, g.n_z, self._bounds, *out)
        return out[0].reshape(shape), out[1].reshape(shape), out[2].reshape(shape)

    def difference(self, theta_rad: np.ndarray, z_m: np.ndarray, r_m: np.ndarray) -> np.ndarray:
        """Signed normal difference (metres, positive = wearing), the base class's formula in
        one fused pass; NaN where an input is NaN. The inputs broadcast."""
        theta, z, r = np.broadcast_arrays(np.asarray(theta_rad, dtype=np.float64),
                                          np.asarray(z_m, dtype=np.float64),
                                          np.asarray(r_m, dtype=np.float64))
        out = np.empty(theta.size)
        g = self._regions[0].grid
        _difference_regions(np.ascontiguousarray(theta).reshape(-1),
                            np.ascontiguousarray(z).reshape(-1),
                            np.ascontiguousarray(r).reshape(-1), self._coef, g.n_theta,
                            1.0 / g.h_theta_rad, self._z0, self._inv_hv, g.n_z, self._bounds,
                            out)
        return out.reshape(theta.shape)

    def to_params(self) -> dict[str, Any]:
        """``{"method": "bspline", "settings": {...}, "regions": [BSplineRegion.to_dict()]}``."""
        return {"method": self.method, "settings": dict(self._settings),
                "regions": [g.to_dict() for g in self._regions]}

    @classmethod
    def from_params(cls, params: Mapping[str, Any]) -> BSplineSurface:
        """Rebuild from :meth:`to_params` output."""
        if params.get("method", cls.method) != cls.method:
            raise ValueError(f"parameters are for method {params.get('method')!r}, not bspline")
        return cls([BSplineRegion.from_dict(d) for d in params["regions"]],
                   params.get("settings"))

    @property
    def regions(self) -> tuple[BSplineRegion, ...]:
        """The fitted regions, bottom to top."""
        return self._regions


# ---------------------------------------------------------------------------------------------
# the reducible fit


@dataclass(frozen=True, slots=True)
class BSplineState:
    """Between passes: the pass number and, after the first, the control points (K, m_u, m_v)
    of the previous pass (the gate of a re-gating pass) and the points it dropped."""

    pass_index: int
    ctrl: np.ndarray | None = None
    dropped: int = 0
    counts: tuple[int, ...] = ()
    rms_m: tuple[float, ...] = ()


@dataclass(slots=True)
class BSplinePartial:
    """A chunk's share of a pass: per-region moments (``SplineMoments`` arrays stacked over the
    K regions) and the points the gate dropped."""

    m: np.ndarray
    v: np.ndarray
    sum_w: np.ndarray
    sum_wyy: np.ndarray
    count: np.ndarray
    dropped: int

    def __add__(self, other: BSplinePartial) -> BSplinePartial:
        return BSplinePartial(self.m + other.m, self.v + other.v, self.sum_w + other.sum_w,
                              self.sum_wyy + other.sum_wyy, self.count + other.count,
                              self.dropped + other.dropped)

    def region(self, k: int) -> SplineMoments:
        """Region k's moments."""
        return SplineMoments(self.m[k], self.v[k], float(self.sum_w[k]),
                             float(self.sum_wyy[k]), int(self.count[k]))


class BSplineFit(ReducibleFit):
    """The ``bspline`` fit as one (or, re-gating, two) passes of summed normal equations."""

    def __init__(self, segments: Sequence[Segment], *, n_theta_spans: int = DEFAULT_SPANS,
                 n_z_spans: int = DEFAULT_SPANS, lam: float = DEFAULT_LAMBDA,
                 outlier_m: float = DEFAULT_OUTLIER_M, regate: bool = True) -> None:
        segs = sorted(segments, key=lambda s: s.z_min)
        if not segs:
            raise ValueError("no segments")
        if not (math.isfinite(lam) and lam > 0):
            raise ValueError(f"lam must be positive, got {lam!r}")
        if not (math.isfinite(outlier_m) and outlier_m > 0):
            raise ValueError(f"outlier_m must be a positive length, got {outlier_m!r}")
        self.segments = tuple(segs)
        self.grids = tuple(SplineGrid(int(n_theta_spans), int(n_z_spans), s.z_min, s.z_max)
                           for s in segs)
        self.lam = float(lam)
        self.outlier_m = float(outlier_m)
        self.regate = bool(regate)
        self._table = profile_table(segs)

    def settings(self) -> dict[str, Any]:
        """The fit's parameters, JSON-compatible."""
        g = self.grids[0]
        return {"n_theta_spans": g.n_theta, "n_z_spans": g.n_z, "lam": self.lam,
                "outlier_m": self.outlier_m, "regate": self.regate}

    def start(self) -> BSplineState:
        """First pass: gate about the initial profile."""
        return BSplineState(0)

    def partial(self, state: BSplineState, theta_rad: np.ndarray, z_m: np.ndarray,
                r_m: np.ndarray) -> BSplinePartial:
        """Moments of the gated points of a chunk (map frame: radians, metres, metres)."""
        theta, z, r = _check_points(theta_rad, z_m, r_m)
        k = len(self.grids)
        g = self.grids[0]
        part = BSplinePartial(np.zeros((k, g.n_theta, g.n_z, 7, 7)),
                              np.zeros((k, g.n_theta, g.n_z, 4, 4)), np.zeros(k), np.zeros(k),
                              np.zeros(k, dtype=np.int64), 0)
        ctrl = np.zeros((k, g.m_theta, g.m_z)) if state.ctrl is None else state.ctrl
        z0 = np.array([q.z_min for q in self.grids])
        inv_hv = np.array([1.0 / q.h_z_m for q in self.grids])
        part.dropped = int(_bspline_pass(
            theta, z, r, self._table, state.ctrl is not None, np.ascontiguousarray(ctrl),
            np.ascontiguousarray(g.z_coefficients()), g.n_theta, 1.0 / g.h_theta_rad, z0,
            inv_hv, g.n_z, self.outlier_m, part.m, part.v, part.sum_w, part.sum_wyy,
            part.count))
        return part

    def combine(self, a: BSplinePartial, b: BSplinePartial) -> BSplinePartial:
        """Elementwise sum."""
        return a + b

    def update(self, state: BSplineState, total: BSplinePartial) -> tuple[BSplineState, bool]:
        """Solve every region; a second (re-gating) pass only if the first dropped points."""
        ctrls, counts, rms = [], [], []
        for k, grid in enumerate(self.grids):
            mom = total.region(k)
            ne = normal_equations(grid, mom)
            seg = self.segments[k]
            zs = np.linspace(grid.z_min, grid.z_max, 8 * grid.n_z + 1)
            prior = fit_profile_control(grid, zs, seg.radius(zs)[0])
            q = solve_penalised(grid, ne, mom.count, self.lam, prior)
            ctrls.append(q)
            counts.append(int(mom.count))
            rms.append(math.sqrt(residual_sum_squares(grid, ne, mom, q) / mom.sum_w)
                       if mom.sum_w > 0 else math.nan)
        nxt = BSplineState(state.pass_index + 1, np.stack(ctrls), int(total.dropped),
                           tuple(counts), tuple(rms))
        done = not (state.pass_index == 0 and self.regate and total.dropped > 0)
        return nxt, done

    def finish(self, state: BSplineState) -> BSplineSurface:
        """The surface of the last pass."""
        if state.ctrl is None:
            raise ValueError("the fit has not run a pass")
        regions = [BSplineRegion(g, state.ctrl[k], state.counts[k], state.rms_m[k])
                   for k, g in enumerate(self.grids)]
        settings = self.settings()
        settings.update(passes=state.pass_index, dropped_last_pass=state.dropped)
        return BSplineSurface(regions, settings)


def _check_points(theta_rad: np.ndarray, z_m: np.ndarray, r_m: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The three point arrays as contiguous 1-D float64 of equal length."""
    theta, z, r = (np.ascontiguousarray(a, dtype=np.float64) for a in (theta_rad, z_m, r_m))
    if theta.ndim != 1 or theta.shape != z.shape or theta.shape != r.shape:
        raise ValueError(f"point arrays must be 1-D of equal length, got shapes "
                         f"{theta.shape}, {z.shape}, {r.shape}")
    return theta, z, r


# ---------------------------------------------------------------------------------------------
# kernels


@ngjit_inline
def _region_of(bounds, z):  # pragma: no cover - compiled
    """``segment_index`` of one height: the number of bounds <= z."""
    k = 0
    while k < bounds.size and z >= bounds[k]:
        k += 1
    return k


@ngjit
def _bspline_pass(theta, z, r, table, use_ctrl, ctrl, cz, n_u, inv_hu, z0, inv_hv, n_v,
                  gate_m, m, v, sum_w, sum_wyy, count):  # pragma: no cover - compiled
    dropped = 0
    last = table.shape[0] - 1
    for i in range(theta.size):
        ti = theta[i]
        zi = z[i]
        ri = r[i]
        if not (math.isfinite(ti) and math.isfinite(zi) and math.isfinite(ri)):
            continue
        k = 0
        while k < last and zi >= table[k, 2]:
            k += 1
        su, tu = _span_theta(ti, n_u, inv_hu)
        sv, tv = _span_z(zi, z0[k], inv_hv[k], n_v)
        if use_ctrl:
            i0, i1, i2, i3, b0, b1, b2, b3, c0, c1, c2, c3 = _cell_basis(cz, n_u, su, tu, sv, tv)
            ref = _contract(ctrl[k], i0, i1, i2, i3, sv, b0, b1, b2, b3, c0, c1, c2, c3)
        else:
            ref = _profile_at(table, zi)[0]
        if abs(ri - ref) > gate_m:
            dropped += 1
            continue
        _add_moments(m[k], v[k], su, sv, tu, tv, 1.0, ri)
        sum_w[k] += 1.0
        sum_wyy[k] += ri * ri
        count[k] += 1
    return dropped


@ngjit
def _evaluate_regions(theta, z, coef, n_u, inv_hu, z0, inv_hv, n_v, bounds, r_out, dt_out,
                      dz_out):  # pragma: no cover - compiled
    for i in range(theta.size):
        k = _region_of(bounds, z[i])
        r_out[i], dt_out[i], dz_out[i] = _cell_at(coef[k], n_u, inv_hu, z0[k], inv_hv[k], n_v,
                                                  theta[i], z[i])


@ngjit
def _difference_regions(theta, z, r, coef, n_u, inv_hu, z0, inv_hv, n_v, bounds,
                        out):  # pragma: no cover - compiled
    # in blocks of DIFF_BLOCK points (see spline_basis)
    rad = np.empty(DIFF_BLOCK)
    d_theta = np.empty(DIFF_BLOCK)
    d_z = np.empty(DIFF_BLOCK)
    for start in range(0, theta.size, DIFF_BLOCK):
        m = min(DIFF_BLOCK, theta.size - start)
        for j in range(m):
            i = start + j
            k = _region_of(bounds, z[i])
            rad[j], d_theta[j], d_z[j] = _cell_at(coef[k], n_u, inv_hu, z0[k], inv_hv[k],
                                                  n_v, theta[i], z[i])
        for j in range(m):
            u = d_theta[j] / rad[j]
            out[start + j] = (r[start + j] - rad[j]) / math.sqrt(1.0 + u * u + d_z[j] * d_z[j])
