"""The ``robust`` reference surface: the segments' continuous profile plus one robust B-spline.

Beyond the paper. The reference radius is R(theta, z) = R0(z) + c(theta, z):

- **R0(z), the profile**: the segments' own cylinders, cones and tori
  (``furnace_wall.tasks.profile.profile_radius``, ``segment_index`` semantics), made continuous by
  construction. At every border the two neighbours are made to meet at the mean of their two
  radii there: each segment gets a linear correction in z that moves its two ends onto its
  borders' meeting radii (the bottom of the first segment and the top of the last stay put).
  Each segment keeps its shape, so a kink stays a kink, and the corrections are linear terms
  the spline absorbs anyway; without them a jump of the initial estimates at a border would be
  a step that no smooth correction can follow.
- **c(theta, z), the correction**: ONE bicubic B-spline over the whole wall's z range
  (``furnace_wall.tasks.surfaces.spline_basis``: periodic and uniform around, clamped along z) fitted to
  r - R0(z), with the same second-difference penalty as the paper's eq. 4,
  n lambda / (m_u m_v), n = the sum of the pass's weights.
- **Knots from the largest feature to find** (the paper's open point: "the adequate number of
  control points can be estimated using the number of control points per unit area"): knot
  spacing h = ``knot_factor`` x ``max_feature_m`` (default 1.0 x 1 m), i.e. mean circumference
  / h spans around and height / h along z, each rounded to an even number and at least 4.
  Two measured limits set it (3 mm noise, Tukey weights, square patches 1-15 cm deep):

  * from above, the distortion: the spline has to follow the wall's waves, and its error
    falls steeply with wavelength / spacing. On the paper's 0.5 m sine (a 5 m wave around its
    10 m wall) a least-squares spline misses by 250 mm RMS at 4 spans (h = 2.5 m: sin 2 theta
    is zero on every knot), 50 mm at 5, 16-20 mm at 6, 3.3 mm at 8 and 1.1 mm at 10 spans
    (h = 1 m): the spacing must stay below about a quarter of the shortest wavelength;
  * from below, the features: a spline cannot follow a bump much narrower than its knot
    spacing, and the robust weights remove what it would still pull, but when the first,
    unweighted, pass absorbs most of a patch the reweighting locks onto it. Single-grid IRLS
    recovers patches as wide as h (median depth error 0.2 mm, worst 7 mm) and fails from
    about 1.2 h (worst 27 mm at 1.2 h, patches absorbed whole at 1.5 h).

  So the spacing is about the largest feature itself, not 2-3 times it: at 2-3 x 1 m the
  paper's own wave is not followed at all. The 2-3 x rule is used where it belongs, in a
  coarse first stage that must not follow the features (below), which extends the working
  range to patches of 1.3 h (worst 9 mm) and about 1.5 h (median 0.4 mm, a few patches
  partly absorbed).
- **Iteratively reweighted least squares, coarse then fine**, so that deterioration does not
  pull the reference towards itself. Stage 0 (``coarse_passes`` = 3 passes) fits the coarse
  grid, half the spans (knot spacing 2 h, every other knot of the fine grid, so its surface
  is exactly one of the fine grid's); stage 1 continues on the fine grid from that surface
  until it converges. Pass 0 is plain least squares (all weights 1); every later pass weighs
  each point by the Tukey biweight (default, c = 4.685) or Huber (k = 1.345) of its residual e
  about the previous pass's surface, in units of s = 1.4826 x median |e| (the MAD about zero:
  a reference's residuals are centred); in stage 1 each weight is also capped by the point's
  weight about the coarse surface at the coarse stage's scale (the anchor), so a patch the
  coarse stage rejected cannot creep back in (where the coarse surface cannot follow the
  distortion its scale is large and the cap loose). The median comes from a histogram of |e|
  (4096 bins, square-root spaced up to ``outlier_m``) that the partials sum like the normal
  equations, so nothing is gathered; it is one pass behind (pass k histograms the residuals
  it weighs and so sets the scale of pass k + 1), and pass 1 uses the RMS residual of pass 0,
  from its normal equations. The fit stops when no control point moved by more than ``tol_m``
  (0.1 mm) in a fine pass after the first, or after ``max_passes`` (12): 6-7 passes on a
  furnace-like wall, 7-12 on the ``paper-*`` walls (the 0.5 m sine converges slowest).
  Fitted in memory (:meth:`RobustFit.fit_in_memory`, the pipeline's way) on more than
  2 x ``COARSE_POINTS`` points, the coarse stage sees every k-th point, k = n // COARSE_POINTS:
  its grid has a quarter of the fine grid's control points, so as many points per control
  point as the fine stage has: the coarse passes cost a fraction of fine ones, and the
  reference moves far less than the scans' noise (each method's time: ``benchmarks/bench_run.py
  --each``).
- **Points**: those with |e| <= ``outlier_m`` (0.3 m) about R0 in pass 0 and about the previous
  surface after (inner structures are dropped; the crests of a distortion larger than the gate
  come back in pass 1).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from furnace_wall.tasks._jit import ngjit, ngjit_inline
from furnace_wall.tasks.profile import Segment, segments_from_dicts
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
    accumulate_moments,
    cell_coefficients,
    evaluate_profile_table,
    evaluate_spline,
    normal_equations,
    profile_table,
    residual_sum_squares,
    solve_penalised,
)

DEFAULT_MAX_FEATURE_M = 1.0
DEFAULT_KNOT_FACTOR = 1.0
DEFAULT_LAMBDA = 1e-4
DEFAULT_OUTLIER_M = 0.3
DEFAULT_MAX_PASSES = 12
DEFAULT_COARSE_PASSES = 3
#: in memory, the coarse stage sees every k-th point, k = n // COARSE_POINTS (at least 1)
COARSE_POINTS = 250_000
DEFAULT_TOL_M = 1e-4
MIN_SPANS = 4
#: bins of the |residual| histogram (square-root spaced over [0, outlier_m])
HIST_BINS = 4096
WEIGHTS = {"tukey": (0, 4.685), "huber": (1, 1.345)}
#: median |e| of a normal distribution is 0.6745 sigma
MAD_TO_SIGMA = 1.4826


def continuous_profile(segments: Sequence[Segment]) -> np.ndarray:
    """The ``spline_basis.profile_table`` of R0(z): the segments made to meet at their borders.

    Border k (between segments k and k + 1, at ``segments[k].z_max``) gets the mean of the two
    segments' radii there; each segment is corrected by the linear function of z that makes its
    ends meet its borders' radii (no correction at the free ends of the first and last).
    """
    segs = sorted(segments, key=lambda s: s.z_min)
    if not segs:
        raise ValueError("no segments")
    n = len(segs)
    border_z = [s.z_max for s in segs[:-1]]
    mismatch = []  # (target - left value, target - right value) at each border
    for k, zb in enumerate(border_z):
        left = float(segs[k].radius(np.array(zb))[0])
        right = float(segs[k + 1].radius(np.array(zb))[0])
        mid = 0.5 * (left + right)
        mismatch.append((mid - left, mid - right))
    linear = []
    for k in range(n):
        lo = border_z[k - 1] if k > 0 else segs[0].z_min
        hi = border_z[k] if k < n - 1 else segs[-1].z_max
        d_lo = mismatch[k - 1][1] if k > 0 else 0.0
        d_hi = mismatch[k][0] if k < n - 1 else 0.0
        slope = (d_hi - d_lo) / (hi - lo) if hi > lo else 0.0
        linear.append((d_lo, slope, lo))
    return profile_table(segs, linear)


def mean_radius(table: np.ndarray, z_min_m: float, z_max_m: float) -> float:
    """Mean radius (metres) of a profile table over [z_min_m, z_max_m] (1001 samples)."""
    zs = np.linspace(z_min_m, z_max_m, 1001)
    return float(np.mean(evaluate_profile_table(table, zs)[0]))


def knot_grid(segments: Sequence[Segment], *, max_feature_m: float = DEFAULT_MAX_FEATURE_M,
              knot_factor: float = DEFAULT_KNOT_FACTOR) -> SplineGrid:
    """The correction's knots from the largest feature to find and the wall's size.

    Knot spacing target h = ``knot_factor * max_feature_m`` (metres); spans around =
    2 pi mean R0 / h and along z = height / h, each rounded to an even number (so that the
    coarse stage's grid, half of it, is nested in it) and at least 4 (the module docstring
    gives the measurements behind the rule).
    """
    if not (math.isfinite(max_feature_m) and max_feature_m > 0):
        raise ValueError(f"max_feature_m must be a positive length, got {max_feature_m!r}")
    if not (math.isfinite(knot_factor) and knot_factor > 0):
        raise ValueError(f"knot_factor must be positive, got {knot_factor!r}")
    segs = sorted(segments, key=lambda s: s.z_min)
    z0, z1 = segs[0].z_min, segs[-1].z_max
    mean_r = mean_radius(continuous_profile(segs), z0, z1)
    h = knot_factor * max_feature_m
    n_theta = max(MIN_SPANS, 2 * int(round(math.pi * mean_r / h)))
    n_z = max(MIN_SPANS, 2 * int(round(0.5 * (z1 - z0) / h)))
    return SplineGrid(n_theta, n_z, z0, z1)


class RobustSurface(ReferenceSurface):
    """Continuous segment profile R0(z) plus a periodic bicubic B-spline correction c."""

    method = "robust"

    def __init__(self, segments: Sequence[Segment], grid: SplineGrid, ctrl: np.ndarray,
                 info: Mapping[str, Any] | None = None) -> None:
        self._segments = tuple(sorted(segments, key=lambda s: s.z_min))
        self._table = continuous_profile(self._segments)
        ctrl = np.ascontiguousarray(ctrl, dtype=np.float64)
        if ctrl.shape != (grid.m_theta, grid.m_z):
            raise ValueError(f"control points of shape {ctrl.shape} for a "
                             f"{(grid.m_theta, grid.m_z)} grid")
        self._grid = grid
        self._ctrl = ctrl
        self._coef = cell_coefficients(grid, ctrl)   # the cells in power form
        self._info = dict(info or {})

    @classmethod
    def fit(cls, theta_rad: np.ndarray, z_m: np.ndarray, r_m: np.ndarray,
            segments: Sequence[Segment], **params: Any) -> RobustSurface:
        """Fit in memory (section points in the map frame); ``params`` as :meth:`reducible`."""
        return cls.reducible(segments, **params).fit_in_memory(
            np.asarray(theta_rad, dtype=np.float64), np.asarray(z_m, dtype=np.float64),
            np.asarray(r_m, dtype=np.float64))

    @classmethod
    def reducible(cls, segments: Sequence[Segment], *,
                  max_feature_m: float = DEFAULT_MAX_FEATURE_M,
                  knot_factor: float = DEFAULT_KNOT_FACTOR, lam: float = DEFAULT_LAMBDA,
                  weight: str = "tukey", tuning: float | None = None,
                  outlier_m: float = DEFAULT_OUTLIER_M, max_passes: int = DEFAULT_MAX_PASSES,
                  tol_m: float = DEFAULT_TOL_M, min_scale_m: float = 1e-4,
                  n_theta_spans: int | None = None, n_z_spans: int | None = None,
                  coarse_passes: int = DEFAULT_COARSE_PASSES) -> RobustFit:
        """The fit as passes of chunk sums, for the pipeline.

        Parameters
        ----------
        segments : sequence of Segment
            The profile (``furnace_wall.tasks.profile``), bottom to top.
        max_feature_m : float
            The largest deterioration to find (metres); sets the knots with ``knot_factor``.
        knot_factor : float
            Knot spacing / max_feature_m.
        lam : float
            lambda of the eq. 4 penalty.
        weight : {"tukey", "huber"}
            The robust weight function.
        tuning : float, optional
            Its tuning constant in units of the scale (default 4.685 Tukey, 1.345 Huber).
        outlier_m : float
            Gate: points farther than this (metres) from the current reference are not used.
        max_passes : int
            Cap on the passes (all stages, the first, unweighted, included).
        tol_m : float
            Converged when no control point moves by more than this (metres).
        min_scale_m : float
            Floor of the robust scale (metres; noise-free data).
        n_theta_spans, n_z_spans : int, optional
            Override the knot rule.
        coarse_passes : int
            Passes on the coarse grid (half the spans) before the fine one; 0: none.
        """
        grid = knot_grid(segments, max_feature_m=max_feature_m, knot_factor=knot_factor)
        if n_theta_spans is not None or n_z_spans is not None:
            grid = SplineGrid(int(n_theta_spans or grid.n_theta), int(n_z_spans or grid.n_z),
                              grid.z_min, grid.z_max)
        return RobustFit(segments, grid, lam=lam, weight=weight, tuning=tuning,
                         outlier_m=outlier_m, max_passes=max_passes, tol_m=tol_m,
                         min_scale_m=min_scale_m, max_feature_m=max_feature_m,
                         knot_factor=knot_factor, coarse_passes=coarse_passes)

    def evaluate(self, theta_rad: np.ndarray, z_m: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """R = R0 + c (metres), dR/dtheta (metres per radian), dR/dz (unitless).

        ``theta_rad`` and ``z_m`` broadcast; NaN in gives NaN out.
        """
        t, zz, shape = flat_points(theta_rad, z_m)
        out = [np.empty(t.size) for _ in range(3)]
        g = self._grid
        _evaluate_robust(t, zz, self._table, self._coef, g.n_theta, 1.0 / g.h_theta_rad,
                         g.z_min, 1.0 / g.h_z_m, g.n_z, *out)
        return out[0].reshape(shape), out[1].reshape(shape), out[2].reshape(shape)

    def difference(self, theta_rad: np.ndarray, z_m: np.ndarray, r_m: np.ndarray) -> np.ndarray:
        """Signed normal difference (metres, positive = wearing), the base class's formula in
        one fused pass; NaN where an input is NaN. The inputs broadcast."""
        theta, z, r = np.broadcast_arrays(np.asarray(theta_rad, dtype=np.float64),
                                          np.asarray(z_m, dtype=np.float64),
                                          np.asarray(r_m, dtype=np.float64))
        out = np.empty(theta.size)
        g = self._grid
        _difference_robust(np.ascontiguousarray(theta).reshape(-1),
                           np.ascontiguousarray(z).reshape(-1),
                           np.ascontiguousarray(r).reshape(-1), self._table, self._coef,
                           g.n_theta, 1.0 / g.h_theta_rad, g.z_min, 1.0 / g.h_z_m, g.n_z, out)
        return out.reshape(theta.shape)

    def profile(self, z_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The continuous profile R0(z) (metres) and dR0/dz."""
        return evaluate_profile_table(self._table, z_m)

    def to_params(self) -> dict[str, Any]:
        """``{"method": "robust", "segments": [...], "grid": {...knots}, "control_m": [[...]],
        "info": {...}}``."""
        return {"method": self.method, "segments": [s.to_dict() for s in self._segments],
                "grid": self._grid.to_dict(), "control_m": self._ctrl.tolist(),
                "info": dict(self._info)}

    @classmethod
    def from_params(cls, params: Mapping[str, Any]) -> RobustSurface:
        """Rebuild from :meth:`to_params` output."""
        if params.get("method", cls.method) != cls.method:
            raise ValueError(f"parameters are for method {params.get('method')!r}, not robust")
        return cls(segments_from_dicts(params["segments"]), SplineGrid.from_dict(params["grid"]),
                   np.asarray(params["control_m"], dtype=np.float64), params.get("info"))

    @property
    def grid(self) -> SplineGrid:
        """The correction's knots."""
        return self._grid

    @property
    def control(self) -> np.ndarray:
        """The correction's control points (m_theta, m_z), metres."""
        return self._ctrl.copy()

    @property
    def info(self) -> dict[str, Any]:
        """Fit statistics: passes, scale, weight, convergence."""
        return dict(self._info)


# ---------------------------------------------------------------------------------------------
# the reducible fit


@dataclass(frozen=True, slots=True)
class RobustState:
    """Between passes: passes run (all stages), the stage of the next pass (0 coarse, 1 fine)
    and the passes run in it, the last control points on that stage's grid (None before the
    first pass), the scale (metres) the next pass weighs with (0: all weights 1), the coarse
    stage's surface on the fine grid and its scale, which cap the fine stage's weights (the
    anchor; None before), and statistics of the last pass."""

    pass_index: int
    stage: int = 0
    stage_pass: int = 0
    ctrl: np.ndarray | None = None
    scale_m: float = 0.0
    anchor: np.ndarray | None = None
    anchor_scale_m: float = 0.0
    change_m: float = math.inf
    n_points: int = 0
    sum_w: float = 0.0
    dropped: int = 0


@dataclass(slots=True)
class RobustPartial:
    """A chunk's share of a pass: the weighted moments, the |residual| histogram (residuals
    about the previous pass's surface, gated points) and the points the gate dropped."""

    moments: SplineMoments
    hist: np.ndarray
    dropped: int

    def __add__(self, other: RobustPartial) -> RobustPartial:
        return RobustPartial(self.moments + other.moments, self.hist + other.hist,
                             self.dropped + other.dropped)


class RobustFit(ReducibleFit):
    """The ``robust`` fit: reweighted passes of summed normal equations, coarse then fine.

    Stage 0 runs ``coarse_passes`` passes (the first unweighted) on the coarse grid, half the
    fine grid's spans (its knots are every other fine knot, so its surface is exactly one of
    the fine grid's): at twice the spacing it cannot follow patches up to about twice
    ``max_feature_m``, so its residuals mark them. Stage 1 continues on the fine grid from that
    surface, and every point's weight is also capped by its weight about the coarse surface
    (the anchor): a large patch the coarse stage rejected cannot creep back into the fine fit.
    Where the coarse surface cannot follow the distortion either (its scale is then large),
    the cap is loose and the fine stage reweighs on its own.
    """

    def __init__(self, segments: Sequence[Segment], grid: SplineGrid, *,
                 lam: float = DEFAULT_LAMBDA, weight: str = "tukey",
                 tuning: float | None = None, outlier_m: float = DEFAULT_OUTLIER_M,
                 max_passes: int = DEFAULT_MAX_PASSES, tol_m: float = DEFAULT_TOL_M,
                 min_scale_m: float = 1e-4, max_feature_m: float = DEFAULT_MAX_FEATURE_M,
                 knot_factor: float = DEFAULT_KNOT_FACTOR,
                 coarse_passes: int = DEFAULT_COARSE_PASSES) -> None:
        segs = sorted(segments, key=lambda s: s.z_min)
        if not segs:
            raise ValueError("no segments")
        if weight not in WEIGHTS:
            raise ValueError(f"weight {weight!r} is not one of {sorted(WEIGHTS)}")
        for name, val in (("lam", lam), ("outlier_m", outlier_m), ("tol_m", tol_m),
                          ("min_scale_m", min_scale_m)):
            if not (math.isfinite(val) and val > 0):
                raise ValueError(f"{name} must be positive, got {val!r}")
        if int(max_passes) < 2:
            raise ValueError(f"max_passes must be at least 2, got {max_passes!r}")
        if int(coarse_passes) < 0:
            raise ValueError(f"coarse_passes must be >= 0, got {coarse_passes!r}")
        self.segments = tuple(segs)
        self.grid = grid
        self.lam = float(lam)
        self.weight = weight
        self.weight_code, default_tuning = WEIGHTS[weight]
        self.tuning = float(default_tuning if tuning is None else tuning)
        if not (math.isfinite(self.tuning) and self.tuning > 0):
            raise ValueError(f"tuning must be positive, got {tuning!r}")
        self.outlier_m = float(outlier_m)
        self.max_passes = int(max_passes)
        self.tol_m = float(tol_m)
        self.min_scale_m = float(min_scale_m)
        self.max_feature_m = float(max_feature_m)
        self.knot_factor = float(knot_factor)
        coarse = coarse_grid(grid)
        self.coarse_passes = int(coarse_passes) if coarse != grid else 0
        #: the grids of stage 0 (coarse) and stage 1 (the fitted surface's)
        self.grids = (coarse, grid)
        self._table = continuous_profile(segs)
        #: stride of the coarse stage's points (``fit_in_memory``; 1 through the passes)
        self.coarse_stride = 1

    def start(self) -> RobustState:
        """Pass 0: the profile alone as the reference, all weights 1, on the coarse grid (the
        fine one when there is no coarse stage)."""
        return RobustState(0, stage=0 if self.coarse_passes > 0 else 1)

    def partial(self, state: RobustState, theta_rad: np.ndarray, z_m: np.ndarray,
                r_m: np.ndarray) -> RobustPartial:
        """Weighted moments and residual histogram of a chunk (map frame)."""
        theta, z, r = (np.ascontiguousarray(a, dtype=np.float64) for a in (theta_rad, z_m, r_m))
        if theta.ndim != 1 or theta.shape != z.shape or theta.shape != r.shape:
            raise ValueError(f"point arrays must be 1-D of equal length, got shapes "
                             f"{theta.shape}, {z.shape}, {r.shape}")
        g = self.grids[state.stage]
        mom = SplineMoments.zeros(g)
        hist = np.zeros(HIST_BINS, dtype=np.int64)
        zero = np.zeros((g.m_theta, g.m_z))
        ref = zero if state.ctrl is None else np.ascontiguousarray(state.ctrl)
        anchor = zero if state.anchor is None else np.ascontiguousarray(state.anchor)
        params = np.array([self.outlier_m, state.scale_m, self.weight_code, self.tuning,
                           state.anchor_scale_m])
        sum_w, sum_wyy, count, dropped = _robust_pass(
            theta, z, r, self._table, g.z_coefficients(), _packed(g), ref,
            state.ctrl is not None, anchor, state.anchor is not None, params, mom.m, mom.v,
            hist)
        mom.sum_w, mom.sum_wyy, mom.count = sum_w, sum_wyy, count
        return RobustPartial(mom, hist, int(dropped))

    def combine(self, a: RobustPartial, b: RobustPartial) -> RobustPartial:
        """Elementwise sum."""
        return a + b

    def fit_in_memory(self, theta_rad: np.ndarray, z_m: np.ndarray, r_m: np.ndarray,
                      *, chunk: int = 250_000, max_passes: int = 50,
                      coarse_points: int = COARSE_POINTS) -> RobustSurface:
        """The passes on arrays in one process; the coarse stage sees every k-th point,
        k = max(1, n // ``coarse_points``) (module docstring), the fine stage all of them."""
        self.coarse_stride = max(1, int(theta_rad.size) // max(int(coarse_points), 1))
        state = self.start()
        for _ in range(max_passes):
            k = self.coarse_stride if state.stage == 0 else 1
            theta, z, r = theta_rad[::k], z_m[::k], r_m[::k]
            total = None
            for s in range(0, max(theta.size, 1), chunk):
                part = self.partial(state, theta[s:s + chunk], z[s:s + chunk], r[s:s + chunk])
                total = part if total is None else self.combine(total, part)
            state, done = self.update(state, total)
            if done:
                break
        return self.finish(state)

    def update(self, state: RobustState, total: RobustPartial) -> tuple[RobustState, bool]:
        """Solve the pass, set the next pass's scale and stage, test convergence."""
        g = self.grids[state.stage]
        mom = total.moments
        ne = normal_equations(g, mom)
        q = solve_penalised(g, ne, mom.sum_w, self.lam, np.zeros((g.m_theta, g.m_z)))
        if state.ctrl is None:
            # scale of pass 1: RMS residual of this least-squares fit, from its normal equations
            scale = (math.sqrt(residual_sum_squares(g, ne, mom, q) / mom.sum_w)
                     if mom.sum_w > 0 else self.outlier_m)
        else:
            scale = MAD_TO_SIGMA * histogram_median(total.hist, self.outlier_m)
        scale = max(scale, self.min_scale_m)
        # the first pass of a stage weighs against the previous stage's surface: no change
        change = (float(np.max(np.abs(q - state.ctrl)))
                  if state.ctrl is not None and state.stage_pass > 0 else math.inf)
        passes = state.pass_index + 1
        stage, stage_pass = state.stage, state.stage_pass + 1
        anchor, anchor_scale = state.anchor, state.anchor_scale_m
        done = False
        if stage == 0:
            if stage_pass >= self.coarse_passes or change < self.tol_m:
                q = refine(self.grids[0], q, self.grid)   # exact: the grids are nested
                stage, stage_pass = 1, 0
                anchor, anchor_scale = q, scale
        else:
            done = stage_pass >= 2 and change < self.tol_m
        done = done or passes >= self.max_passes
        nxt = RobustState(passes, stage, stage_pass, q, scale, anchor, anchor_scale, change,
                          int(mom.count), float(mom.sum_w), int(total.dropped))
        return nxt, done

    def finish(self, state: RobustState) -> RobustSurface:
        """The surface of the last pass."""
        if state.ctrl is None:
            raise ValueError("the fit has not run a pass")
        ctrl = state.ctrl if state.stage == 1 else refine(self.grids[0], state.ctrl, self.grid)
        fine_passes = state.stage_pass if state.stage == 1 else 0
        info = {"passes": state.pass_index,
                "converged": bool(fine_passes >= 2 and state.change_m < self.tol_m),
                "coarse_passes": state.pass_index - fine_passes,
                "coarse_spans": [self.grids[0].n_theta, self.grids[0].n_z],
                "coarse_stride": self.coarse_stride,
                "last_change_m": None if not math.isfinite(state.change_m)
                else float(state.change_m),
                "scale_m": float(state.scale_m), "n_points": state.n_points,
                "sum_weights": state.sum_w, "dropped": state.dropped, "weight": self.weight,
                "tuning": self.tuning, "lam": self.lam, "outlier_m": self.outlier_m,
                "max_feature_m": self.max_feature_m, "knot_factor": self.knot_factor,
                "knot_spacing_m": [2.0 * math.pi * mean_radius(self._table, self.grid.z_min,
                                                               self.grid.z_max)
                                   / self.grid.n_theta, self.grid.h_z_m]}
        return RobustSurface(self.segments, self.grid, ctrl, info)


def coarse_grid(grid: SplineGrid) -> SplineGrid:
    """Half the spans each way where that leaves at least 4 and the count is even (the coarse
    knots are then every other knot of ``grid``), else the same spans."""
    def half(n: int) -> int:
        return n // 2 if n % 2 == 0 and n // 2 >= MIN_SPANS else n
    return SplineGrid(half(grid.n_theta), half(grid.n_z), grid.z_min, grid.z_max)


def refine(coarse: SplineGrid, ctrl: np.ndarray, fine: SplineGrid) -> np.ndarray:
    """Control points on ``fine`` of the surface closest to ``coarse``'s (least squares on
    8 x 8 samples a fine cell; exact to rounding when the knots are nested)."""
    if (coarse.n_theta, coarse.n_z) == (fine.n_theta, fine.n_z):
        return np.array(ctrl, dtype=np.float64, copy=True)
    t, z = np.meshgrid(np.arange(8 * fine.n_theta) * (2.0 * math.pi / (8 * fine.n_theta)),
                       np.linspace(fine.z_min, fine.z_max, 8 * fine.n_z + 1), indexing="ij")
    t, z = t.reshape(-1), z.reshape(-1)
    mom = accumulate_moments(fine, t, z, evaluate_spline(coarse, ctrl, t, z)[0])
    return solve_penalised(fine, normal_equations(fine, mom), mom.count, 1e-14)


def _packed(grid: SplineGrid) -> np.ndarray:
    """A grid as the kernel's (n_theta, 1 / h_theta, z_min, 1 / h_z, n_z) array."""
    return np.array([grid.n_theta, 1.0 / grid.h_theta_rad, grid.z_min, 1.0 / grid.h_z_m,
                     grid.n_z])


def histogram_median(hist: np.ndarray, max_abs_m: float) -> float:
    """Median |e| (metres) from a square-root spaced histogram over [0, ``max_abs_m``].

    Bin j holds sqrt(|e| / max_abs_m) in [j / n, (j + 1) / n); the median is interpolated
    linearly in sqrt(|e|) inside its bin. 0 for an empty histogram.
    """
    total = int(hist.sum())
    if total == 0:
        return 0.0
    n = hist.size
    cum = np.cumsum(hist)
    half = 0.5 * total
    j = int(np.searchsorted(cum, half, side="left"))
    before = float(cum[j - 1]) if j > 0 else 0.0
    frac = (half - before) / float(hist[j]) if hist[j] > 0 else 0.0
    x = (j + frac) / n
    return float(max_abs_m * x * x)


# ---------------------------------------------------------------------------------------------
# kernels


@ngjit_inline
def _robust_weight(e, inv_cs, code):  # pragma: no cover - compiled
    """Tukey (code 0) or Huber (code 1) weight of residual e; inv_cs = 1 / (tuning * scale)."""
    u = abs(e) * inv_cs
    if code == 0:
        if u >= 1.0:
            return 0.0
        a = 1.0 - u * u
        return a * a
    if u <= 1.0:
        return 1.0
    return 1.0 / u


@ngjit
def _robust_pass(theta, z, r, table, cz, grid, ref, use_ref, anchor, use_anchor, params, m, v,
                 hist):  # pragma: no cover - compiled
    """One pass on one grid, packed (n_theta, 1 / h_theta, z_min, 1 / h_z, n_z); ``params`` =
    (gate_m, scale_m, weight code, tuning, anchor scale_m). The residual about R0 + ``ref``
    (when used) is gated, histogrammed and weighted (scale 0: weight 1), the weight capped by
    that of the residual about R0 + ``anchor`` (when used); moments of y = r - R0."""
    gate_m = params[0]
    scale_m = params[1]
    code = int(params[2])
    inv_cs = 1.0 / (params[3] * scale_m) if scale_m > 0.0 else 0.0
    inv_ca = 1.0 / (params[3] * params[4]) if params[4] > 0.0 else 0.0
    n_u = int(grid[0])
    inv_hu = grid[1]
    z0 = grid[2]
    inv_hv = grid[3]
    n_v = int(grid[4])
    n_bins = hist.size
    inv_gate = 1.0 / gate_m
    sum_w = 0.0
    sum_wyy = 0.0
    count = 0
    dropped = 0
    for i in range(theta.size):
        ti = theta[i]
        zi = z[i]
        ri = r[i]
        if not (math.isfinite(ti) and math.isfinite(zi) and math.isfinite(ri)):
            continue
        y = ri - _profile_at(table, zi)[0]
        su, tu = _span_theta(ti, n_u, inv_hu)
        sv, tv = _span_z(zi, z0, inv_hv, n_v)
        i0, i1, i2, i3, b0, b1, b2, b3, c0, c1, c2, c3 = _cell_basis(cz, n_u, su, tu, sv, tv)
        e = y
        if use_ref:
            e = y - _contract(ref, i0, i1, i2, i3, sv, b0, b1, b2, b3, c0, c1, c2, c3)
        ae = abs(e)
        if ae > gate_m:
            dropped += 1
            continue
        j = int(math.sqrt(ae * inv_gate) * n_bins)
        if j >= n_bins:
            j = n_bins - 1
        hist[j] += 1
        count += 1
        w = 1.0
        if scale_m > 0.0:
            w = _robust_weight(e, inv_cs, code)
        if use_anchor and w > 0.0:
            ea = y - _contract(anchor, i0, i1, i2, i3, sv, b0, b1, b2, b3, c0, c1, c2, c3)
            wa = _robust_weight(ea, inv_ca, code)
            if wa < w:
                w = wa
        if w <= 0.0:
            continue
        _add_moments(m, v, su, sv, tu, tv, w, w * y)
        sum_w += w
        sum_wyy += w * y * y
    return sum_w, sum_wyy, count, dropped


@ngjit
def _evaluate_robust(theta, z, table, coef, n_u, inv_hu, z0, inv_hv, n_v, r_out, dt_out,
                     dz_out):  # pragma: no cover - compiled
    for i in range(theta.size):
        c, ct, cdz = _cell_at(coef, n_u, inv_hu, z0, inv_hv, n_v, theta[i], z[i])
        r0, d0 = _profile_at(table, z[i])
        r_out[i] = r0 + c
        dt_out[i] = ct
        dz_out[i] = d0 + cdz


@ngjit
def _difference_robust(theta, z, r, table, coef, n_u, inv_hu, z0, inv_hv, n_v,
                       out):  # pragma: no cover - compiled
    # in blocks of DIFF_BLOCK points (see spline_basis)
    rad = np.empty(DIFF_BLOCK)
    d_theta = np.empty(DIFF_BLOCK)
    d_z = np.empty(DIFF_BLOCK)
    for start in range(0, theta.size, DIFF_BLOCK):
        m = min(DIFF_BLOCK, theta.size - start)
        for j in range(m):
            i = start + j
            c, ct, cdz = _cell_at(coef, n_u, inv_hu, z0, inv_hv, n_v, theta[i], z[i])
            r0, d0 = _profile_at(table, z[i])
            rad[j] = r0 + c
            d_theta[j] = ct
            d_z[j] = d0 + cdz
        for j in range(m):
            u = d_theta[j] / rad[j]
            out[start + j] = (r[start + j] - rad[j]) / math.sqrt(1.0 + u * u + d_z[j] * d_z[j])
