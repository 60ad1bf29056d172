"""The ``nominal`` reference surface: one cylinder, cone or torus per segment (paper section 3.1).

Each segment is fitted to its section points by the faithful least squares of Lukacs, Marshall &
Martin (1998), solved by Levenberg-Marquardt with an analytic Jacobian (:func:`lm_fit`: MINPACK's
``lmder`` strategy and stopping tests on the normal equations, each evaluation one numba pass over
the points; it gives MINPACK's surfaces to 5 nm, faster and without BLAS threads), with the
axis DIRECTION fixed to the centre line (the
map frame's z axis), as the paper does because short segments make the direction unstable. The
axis POSITION is free: every segment gets its own offset (a, b) from the map axis (metres along
the map frame's e1, e2), so a fitted surface is an offset surface of revolution
(``furnace_wall.tasks.surfaces.revolution``) and the nominal surface may jump at segment borders, as the
paper's does.

The distance functions minimised (exactly these forms)
------------------------------------------------------
With the direction fixed, every horizontal section of a cylinder or cone is a circle, and the
faithful distance is Lukacs' circle/cylinder form in the horizontal plane. For a point with
horizontal position p' (metres) and u = |p' - c| its distance from the segment's axis through c:

- **cylinder**, radius R: d~ = (u^2 - R^2) / (2 R). Following Lukacs, it is written in the
  reparametrisation that has no singularity at zero curvature: parameters (rho, phi, kappa),
  kappa = 1/R the curvature, n = (cos phi, sin phi) the unit normal and rho the signed distance
  from the chart origin O to the circle along n (the circle's point nearest O is O + rho n, the
  centre c = O + (rho + 1/kappa) n). With q = p' - O and w = q - rho n:

      d~ = (kappa / 2) |w|^2 - <w, n>

  Lukacs put O at the coordinate origin; here O is the initial surface's point at theta = 0 on
  the map's e1 axis (a point on the wall), because with O on the map axis, i.e. near the circle's
  centre, the chart (rho, phi) is itself singular (phi undefined when the centre is at O).
- **cone**, radius R(z) = 1/kappa + s (z - z_ref) (kappa the curvature at the reference height
  z_ref = the segment's mid-height, s = dR/dz = tan of the signed half-angle psi): each section
  is the circle of the same chart with rho(z) = rho - s (z - z_ref) and kappa(z) = 1/R(z) =
  kappa / (1 + kappa s (z - z_ref)); the section's faithful distance is scaled by cos psi =
  1 / sqrt(1 + s^2) so that, to first order, it is the orthogonal distance to the cone:

      d~ = cos(psi) [ (kappa(z) / 2) |w(z)|^2 - <w(z), n> ],   w(z) = q - rho(z) n.

  This equals cos(psi) (u^2 - R(z)^2) / (2 R(z)). Free: rho, phi, kappa, s (4 parameters: the
  axis offset, the radius at z_ref and the slope).
- **torus** (``furnace_wall.tasks.profile`` semantics: tube centre circle at height center_z and radius
  center_r about the axis, tube radius A, sign +1 when the wall is the outer half of the tube):
  the meridian section is a circle, and we use the faithful circle form in the meridian
  half-plane, with the exact horizontal distance u = |p' - (a, b)| (regular: u is the wall radius,
  metres, never near 0):

      d~ = sign ((u - center_r)^2 + (z - center_z)^2 - A^2) / (2 A).

  Free: a, b, center_z, center_r, A (5 parameters); the sign is kept.

All forms are positive away from the axis (wearing) and equal the orthogonal distance d to first
order: d~ = d (1 + d / (2 * curvature radius)).

Points and weights
------------------
The points of a segment (``select_segment_points``) are the finite section points with
z_min + trim <= z < z_max - trim (trim = min(trim_m, 10 % of the segment height)) and with
|r - R0(z)| <= outlier_m about the INITIAL segment (radially from the map axis), which drops inner
structures; if more than ``max_points`` remain, every k-th is kept, k = ceil(n / max_points), a
deterministic subsample: the fit needs parameters far more precise than the noise (with 3 mm noise
300 k points give the offset to ~10 micrometres), not all points. Optional per-point weights w
multiply the squared residuals (paper eq. 2: the strips method weights one strip's points by 100).
The RMS reported is the unweighted RMS of d~ over the points used.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from furnace_wall.tasks._jit import ngjit, ngjit_inline
from furnace_wall.tasks.kinds import CONE as _CONE
from furnace_wall.tasks.kinds import CYLINDER as _CYLINDER
from furnace_wall.tasks.kinds import TORUS as _TORUS
from furnace_wall.tasks.kinds import SegmentKind
from furnace_wall.tasks.profile import Segment
from furnace_wall.tasks.surfaces.base import ReferenceSurface
from furnace_wall.tasks.surfaces.revolution import (
    evaluate_offset_profile,
    offset_profile_difference,
    segment_table,
)

logger = logging.getLogger(__name__)

_FIT_TOL = 1e-12  # ftol, xtol and gtol of the LM solver (relative, as MINPACK's lmder)


@dataclass(frozen=True, slots=True)
class FittedSegment:
    """One fitted segment: its surface about its own axis, the axis offset and fit statistics.

    ``segment`` holds the parameters about the segment's own axis, which passes through
    ``offset_m`` = (a, b) of the map's horizontal plane (metres) parallel to the map axis.
    ``rms_m`` is the unweighted RMS faithful distance of the ``n_points`` points used (NaN when
    the segment had too few points and kept its initial parameters, ``converged`` False).
    """

    segment: Segment
    offset_m: tuple[float, float]
    rms_m: float
    n_points: int
    converged: bool

    def evaluate(
        self, theta_rad: np.ndarray, z_m: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """R, dR/dtheta, dR/dz from the map axis of this segment's surface, extended past its
        range (metres, metres per radian, unitless)."""
        return evaluate_offset_profile(
            theta_rad, z_m, segment_table([self.segment], [self.offset_m])
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-compatible form (NaN RMS as None)."""
        return {
            "type": self.segment.type,
            "z_min": float(self.segment.z_min),
            "z_max": float(self.segment.z_max),
            "offset_m": [float(self.offset_m[0]), float(self.offset_m[1])],
            "params": {k: float(v) for k, v in self.segment.params.items()},
            "rms_m": None if not math.isfinite(self.rms_m) else float(self.rms_m),
            "n_points": int(self.n_points),
            "converged": bool(self.converged),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> FittedSegment:
        """Inverse of :meth:`to_dict`."""
        seg = Segment(
            str(d["type"]),
            float(d["z_min"]),
            float(d["z_max"]),
            {k: float(v) for k, v in d["params"].items()},
        )
        a, b = (float(v) for v in d["offset_m"])
        rms = d.get("rms_m")
        return cls(
            seg,
            (a, b),
            math.nan if rms is None else float(rms),
            int(d["n_points"]),
            bool(d["converged"]),
        )


def select_segment_points(
    theta_rad: np.ndarray,
    z_m: np.ndarray,
    r_m: np.ndarray,
    segment: Segment,
    *,
    outlier_m: float = 0.3,
    trim_m: float = 0.05,
    max_points: int = 300_000,
) -> np.ndarray:
    """Indices of the points a segment is fitted to (see the module docstring).

    Parameters
    ----------
    theta_rad, z_m, r_m : 1-D float64 arrays
        Section points in the map frame (radians, metres, metres).
    segment : Segment
        The initial segment (about the map axis).
    outlier_m : float
        Points farther than this radially from the initial surface are dropped (metres).
    trim_m : float
        Points closer than this to the segment's z borders are dropped (metres; at most 10 % of
        the segment height).
    max_points : int
        Cap: every k-th of the remaining points is kept, k = ceil(n / max_points).

    Returns
    -------
    np.ndarray
        int64 indices into the inputs, increasing.
    """
    theta, z, r = _check_points(theta_rad, z_m, r_m)
    if max_points < 1:
        raise ValueError(f"max_points must be positive, got {max_points}")
    trim = min(max(float(trim_m), 0.0), 0.1 * (segment.z_max - segment.z_min))
    mask = (z >= segment.z_min + trim) & (z < segment.z_max - trim)
    mask &= np.isfinite(theta) & np.isfinite(r)
    idx = np.flatnonzero(mask)
    rho0, _ = segment.radius(z[idx])
    idx = idx[np.abs(r[idx] - rho0) <= outlier_m]
    step = -(-idx.size // max_points)
    return idx[::step] if step > 1 else idx


def fit_segment(
    theta_rad: np.ndarray,
    z_m: np.ndarray,
    r_m: np.ndarray,
    segment: Segment,
    weights: np.ndarray | None = None,
    *,
    outlier_m: float = 0.3,
    trim_m: float = 0.05,
    max_points: int = 300_000,
    min_points: int = 50,
    select: bool = True,
) -> FittedSegment:
    """Fit one segment's surface (direction fixed to the map axis) by faithful least squares.

    Parameters
    ----------
    theta_rad, z_m, r_m : 1-D float64 arrays
        Section points in the map frame (radians, metres, metres); may hold the whole wall.
    segment : Segment
        The initial segment about the map axis: its type, z range and starting parameters.
    weights : 1-D array, optional
        Non-negative weight of each input point on its squared residual (default all 1).
    outlier_m, trim_m, max_points
        Point selection, see :func:`select_segment_points`.
    min_points : int
        With fewer points selected the segment keeps its initial parameters, offset (0, 0),
        ``converged`` False (logged, not raised: one occluded segment should not stop a job).
    select : bool
        False: fit to exactly the points given (already selected by the caller).

    Returns
    -------
    FittedSegment
        Parameters about the segment's own axis, the axis offset (metres), RMS and point count.
    """
    theta, z, r = _check_points(theta_rad, z_m, r_m)
    if weights is not None:
        weights = np.asarray(weights, dtype=np.float64)
        if weights.shape != theta.shape:
            raise ValueError(f"weights have shape {weights.shape}, points {theta.shape}")
        if not np.all(np.isfinite(weights) & (weights >= 0)):
            raise ValueError("weights must be finite and non-negative")
    if select:
        idx = select_segment_points(
            theta, z, r, segment, outlier_m=outlier_m, trim_m=trim_m, max_points=max_points
        )
        theta, z, r = theta[idx], z[idx], r[idx]
        if weights is not None:
            weights = weights[idx]
    if theta.size < max(min_points, 6):
        logger.warning(
            "segment %s [%.3f, %.3f) m has %d points; keeping its initial surface",
            segment.type,
            segment.z_min,
            segment.z_max,
            theta.size,
        )
        return FittedSegment(segment, (0.0, 0.0), math.nan, int(theta.size), False)
    x = r * np.cos(theta)
    y = r * np.sin(theta)
    model: _SectionModel | _TorusModel
    model = (
        _TorusModel(segment, x, y, z)
        if segment.type == SegmentKind.TORUS
        else _SectionModel(segment, x, y, z)
    )
    p, converged, rms = lm_fit(model, weights, model.initial())
    fitted, offset = model.result(p)
    if not converged:
        logger.warning(
            "segment %s [%.3f, %.3f) m: LM did not converge",
            segment.type,
            segment.z_min,
            segment.z_max,
        )
    return FittedSegment(fitted, offset, rms, int(theta.size), converged)


class NominalSurface(ReferenceSurface):
    """One fitted cylinder/cone/torus per segment, each about its own offset axis."""

    method = "nominal"

    def __init__(self, fitted: Sequence[FittedSegment]) -> None:
        items = sorted(fitted, key=lambda f: f.segment.z_min)
        if not items:
            raise ValueError("no segments")
        self._fitted = tuple(items)
        self._table = segment_table([f.segment for f in items], [f.offset_m for f in items])

    @classmethod
    def fit(
        cls,
        theta_rad: np.ndarray,
        z_m: np.ndarray,
        r_m: np.ndarray,
        segments: Sequence[Segment],
        *,
        outlier_m: float = 0.3,
        max_points: int = 300_000,
        trim_m: float = 0.05,
        min_points: int = 50,
    ) -> NominalSurface:
        """Fit every segment to its section points (map frame: radians, metres, metres).

        Parameters
        ----------
        theta_rad, z_m, r_m : 1-D float64 arrays of equal length
            Section points in the map frame.
        segments : sequence of Segment
            The initial segments (``furnace_wall.tasks.profile``), about the map axis.
        outlier_m, max_points, trim_m, min_points
            See :func:`fit_segment` and :func:`select_segment_points`.
        """
        theta, z, r = _check_points(theta_rad, z_m, r_m)
        segs = sorted(segments, key=lambda s: s.z_min)
        return cls(
            [
                fit_segment(
                    theta,
                    z,
                    r,
                    s,
                    outlier_m=outlier_m,
                    trim_m=trim_m,
                    max_points=max_points,
                    min_points=min_points,
                )
                for s in segs
            ]
        )

    def evaluate(
        self, theta_rad: np.ndarray, z_m: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """R (metres), dR/dtheta (metres per radian), dR/dz of the segment each z falls in."""
        return evaluate_offset_profile(theta_rad, z_m, self._table)

    def difference(self, theta_rad: np.ndarray, z_m: np.ndarray, r_m: np.ndarray) -> np.ndarray:
        """Signed normal difference (metres, positive = wearing) in one fused pass
        (``revolution.offset_profile_difference``); equal to the base class's formula."""
        return offset_profile_difference(theta_rad, z_m, r_m, self._table)

    def to_params(self) -> dict[str, Any]:
        """``{"method": "nominal", "segments": [FittedSegment.to_dict(), ...]}``."""
        return {"method": self.method, "segments": [f.to_dict() for f in self._fitted]}

    @classmethod
    def from_params(cls, params: Mapping[str, Any]) -> NominalSurface:
        """Rebuild from :meth:`to_params` output."""
        if params.get("method", cls.method) != cls.method:
            raise ValueError(f"parameters are for method {params.get('method')!r}, not nominal")
        return cls([FittedSegment.from_dict(d) for d in params["segments"]])

    @property
    def segments(self) -> list[Segment]:
        """The fitted segments (parameters about each segment's own axis), bottom to top."""
        return [f.segment for f in self._fitted]

    @property
    def fitted(self) -> tuple[FittedSegment, ...]:
        """The fitted segments with their offsets and statistics, bottom to top."""
        return self._fitted


def _check_points(
    theta_rad: np.ndarray, z_m: np.ndarray, r_m: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The three point arrays as 1-D float64 of equal length."""
    theta = np.asarray(theta_rad, dtype=np.float64)
    z = np.asarray(z_m, dtype=np.float64)
    r = np.asarray(r_m, dtype=np.float64)
    if theta.ndim != 1 or theta.shape != z.shape or theta.shape != r.shape:
        raise ValueError(
            f"point arrays must be 1-D of equal length, got shapes "
            f"{theta.shape}, {z.shape}, {r.shape}"
        )
    return theta, z, r


class _SectionModel:
    """Cylinder or cone in Lukacs' chart (rho, phi, kappa[, s]) about the origin O on the wall."""

    def __init__(self, segment: Segment, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> None:
        self.segment = segment
        self.cone = segment.type == SegmentKind.CONE
        self.kind = _CONE if self.cone else _CYLINDER
        self.sign = 0.0
        self.z_ref = 0.5 * (segment.z_min + segment.z_max)
        r_arr, slope_arr = segment.radius(np.array(self.z_ref))
        r_ref, slope = float(r_arr), float(slope_arr)
        if not r_ref > 0:
            raise ValueError(f"{segment.type} segment has radius {r_ref} at z = {self.z_ref}")
        self.origin = (r_ref, 0.0)  # O: the initial wall at theta = 0 (map axis at (0, 0))
        self.r_ref0 = r_ref
        self.slope0 = slope
        # the kernels' data columns: q = p' - O and z - z_ref
        self.data = (x - self.origin[0], y - self.origin[1], z - self.z_ref)

    def initial(self) -> np.ndarray:
        # centre at the map axis: n = -e1 (phi = pi), rho = 0 (O on the circle), kappa = 1/R
        p = [0.0, math.pi, 1.0 / self.r_ref0]
        return np.array(p + [self.slope0] if self.cone else p)

    def residuals(self, p: np.ndarray) -> np.ndarray:
        return _model_rows(self, p)[0]

    def jacobian(self, p: np.ndarray) -> np.ndarray:
        return _model_rows(self, p)[1]

    def result(self, p: np.ndarray) -> tuple[Segment, tuple[float, float]]:
        rho, phi, kappa = (float(v) for v in p[:3])
        radius_ref = 1.0 / kappa
        a = self.origin[0] + (rho + radius_ref) * math.cos(phi)
        b = self.origin[1] + (rho + radius_ref) * math.sin(phi)
        seg = self.segment
        if self.cone:
            s = float(p[3])
            params = {
                "radius_bottom": radius_ref + s * (seg.z_min - self.z_ref),
                "radius_top": radius_ref + s * (seg.z_max - self.z_ref),
            }
        else:
            params = {"radius": radius_ref}
        return Segment(seg.type, seg.z_min, seg.z_max, params), (a, b)


class _TorusModel:
    """Torus (a, b, center_z, center_r, tube_radius), faithful circle form in the meridian plane."""

    def __init__(self, segment: Segment, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> None:
        self.segment = segment
        self.kind = _TORUS
        self.sign = 1.0 if float(segment.params["sign"]) >= 0 else -1.0
        self.data = (x, y, z)

    def initial(self) -> np.ndarray:
        p = self.segment.params
        return np.array([0.0, 0.0, p["center_z"], p["center_r"], p["tube_radius"]], dtype=float)

    def residuals(self, p: np.ndarray) -> np.ndarray:
        return _model_rows(self, p)[0]

    def jacobian(self, p: np.ndarray) -> np.ndarray:
        return _model_rows(self, p)[1]

    def result(self, p: np.ndarray) -> tuple[Segment, tuple[float, float]]:
        seg = self.segment
        params = {
            "center_z": float(p[2]),
            "center_r": float(p[3]),
            "tube_radius": abs(float(p[4])),
            "sign": self.sign,
        }
        return Segment(seg.type, seg.z_min, seg.z_max, params), (float(p[0]), float(p[1]))


def _model_rows(model: _SectionModel | _TorusModel, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Residuals and Jacobian (n, n_params) of a model at p, from the fit's own kernel."""
    p = np.ascontiguousarray(p, dtype=np.float64)
    d0, d1, d2 = model.data
    res = np.empty(d0.size)
    jac = np.empty((d0.size, p.size))
    _rows(model.kind, p, model.sign, d0, d1, d2, res, jac)
    return res, jac


# ---------------------------------------------------------------------------------------------
# the faithful distances and the Levenberg-Marquardt solver, in numba


def lm_fit(
    model: _SectionModel | _TorusModel, weights: np.ndarray | None, p0: np.ndarray
) -> tuple[np.ndarray, bool, float]:
    """Minimise sum w d~^2 of a model from p0 by Levenberg-Marquardt.

    MINPACK's ``lmder`` strategy (scaling by the Jacobian's column norms, never shrinking) on
    the normal equations J^T W J, summed by one numba pass over the points per evaluation; the
    damping follows Nielsen. Stops when the actual and predicted relative reductions of the cost
    are both below ``_FIT_TOL``, when the scaled step is below ``_FIT_TOL`` of the scaled
    parameters, or when the scaled gradient is below ``_FIT_TOL`` (all as MINPACK's tests).

    Parameters
    ----------
    model : _SectionModel or _TorusModel
        The model and its points.
    weights : 1-D array or None
        Non-negative weight of each point's squared residual (None: all 1).
    p0 : 1-D array
        Starting parameters.

    Returns
    -------
    p : np.ndarray
        The parameters.
    converged : bool
        A stopping test was met (not the iteration cap) and p is finite.
    rms_m : float
        The unweighted RMS of d~ at p (metres).
    """
    d0, d1, d2 = (np.ascontiguousarray(a, dtype=np.float64) for a in model.data)
    use_w = weights is not None
    w = np.ascontiguousarray(weights, dtype=np.float64) if use_w else np.empty(0)
    p, status, sum_sq = _lm_fit(model.kind, np.array(p0, dtype=np.float64), model.sign, d0, d1,
                                d2, w, use_w, _FIT_TOL, _LM_MAX_ITER)
    rms = math.sqrt(sum_sq / d0.size) if d0.size else math.nan
    return p, bool(status > 0 and np.all(np.isfinite(p))), rms


#: iteration cap of the LM solver (MINPACK's default is 100 evaluations per parameter)
_LM_MAX_ITER = 400


@ngjit_inline
def _section_row(p, cone, c, sn, cpsi, qx, qy, dz, jrow):  # pragma: no cover - compiled
    """d~ of one point (module docstring, cylinder or cone) and its gradient in ``jrow``."""
    rho = p[0]
    kappa = p[2]
    if cone:
        s = p[3]
        g = 1.0 + kappa * s * dz
        rz = rho - s * dz
    else:
        s = 0.0
        g = 1.0
        rz = rho
    kz = kappa / g
    wn = qx * c + qy * sn - rz
    wt = -qx * sn + qy * c
    w2 = wn * wn + wt * wt
    d = 0.5 * kz * w2 - wn
    d_rz = 1.0 - kz * wn
    jrow[0] = cpsi * d_rz
    jrow[1] = -cpsi * (1.0 + kz * rz) * wt
    jrow[2] = cpsi * 0.5 * w2 / (g * g)
    if cone:
        jrow[3] = cpsi * (-dz * d_rz - 0.5 * kz * kz * dz * w2) - s * cpsi * cpsi * cpsi * d
    return cpsi * d


@ngjit_inline
def _torus_row(p, sign, x, y, z, jrow):  # pragma: no cover - compiled
    """d~ of one point (module docstring, torus) and its gradient in ``jrow``."""
    dx = x - p[0]
    dy = y - p[1]
    u = math.sqrt(dx * dx + dy * dy)
    eu = u - p[3]
    ez = z - p[2]
    e2 = eu * eu + ez * ez
    tube = p[4]
    f = sign / tube
    jrow[0] = -f * eu * dx / u
    jrow[1] = -f * eu * dy / u
    jrow[2] = -f * ez
    jrow[3] = -f * eu
    jrow[4] = -sign * (0.5 * e2 / (tube * tube) + 0.5)
    return sign * (e2 - tube * tube) / (2.0 * tube)


@ngjit_inline
def _row(kind, p, sign, c, sn, cpsi, d0, d1, d2, jrow):  # pragma: no cover - compiled
    if kind == _TORUS:
        return _torus_row(p, sign, d0, d1, d2, jrow)
    return _section_row(p, kind == _CONE, c, sn, cpsi, d0, d1, d2, jrow)


@ngjit_inline
def _chart(kind, p):  # pragma: no cover - compiled
    """cos phi, sin phi and cos psi of a section model's parameters (unused for a torus)."""
    if kind == _TORUS:
        return 1.0, 0.0, 1.0
    s = p[3] if kind == _CONE else 0.0
    return math.cos(p[1]), math.sin(p[1]), 1.0 / math.sqrt(1.0 + s * s)


@ngjit
def _rows(kind, p, sign, d0, d1, d2, res, jac):  # pragma: no cover - compiled
    c, sn, cpsi = _chart(kind, p)
    jrow = np.zeros(p.size)
    for i in range(d0.size):
        res[i] = _row(kind, p, sign, c, sn, cpsi, d0[i], d1[i], d2[i], jrow)
        for a in range(p.size):
            jac[i, a] = jrow[a]


@ngjit
def _normal(kind, p, sign, d0, d1, d2, w, use_w, jtj, jtf):  # pragma: no cover - compiled
    """J^T W J and J^T W f at p (in place); returns (sum w f^2, sum f^2)."""
    n = p.size
    c, sn, cpsi = _chart(kind, p)
    jrow = np.zeros(n)
    jtj[:, :] = 0.0
    jtf[:] = 0.0
    wcost = 0.0
    cost = 0.0
    for i in range(d0.size):
        f = _row(kind, p, sign, c, sn, cpsi, d0[i], d1[i], d2[i], jrow)
        wi = w[i] if use_w else 1.0
        cost += f * f
        wf = wi * f
        wcost += wf * f
        for a in range(n):
            wa = wi * jrow[a]
            jtf[a] += wa * f
            for b in range(a + 1):
                jtj[a, b] += wa * jrow[b]
    for a in range(n):
        for b in range(a):
            jtj[b, a] = jtj[a, b]
    return wcost, cost


@ngjit
def _damped_step(jtj, jtf, diag, mu, h):  # pragma: no cover - compiled
    """Solve (J^T W J + mu diag^2) h = -J^T W f by Cholesky; False if not positive definite."""
    n = jtf.size
    lo = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1):
            acc = jtj[i, j] + (mu * diag[i] * diag[i] if i == j else 0.0)
            for k in range(j):
                acc -= lo[i, k] * lo[j, k]
            if i == j:
                if not acc > 0.0:
                    return False
                lo[i, i] = math.sqrt(acc)
            else:
                lo[i, j] = acc / lo[j, j]
    for i in range(n):
        acc = -jtf[i]
        for k in range(i):
            acc -= lo[i, k] * h[k]
        h[i] = acc / lo[i, i]
    for i in range(n - 1, -1, -1):
        acc = h[i]
        for k in range(i + 1, n):
            acc -= lo[k, i] * h[k]
        h[i] = acc / lo[i, i]
    return True


@ngjit
def _lm_fit(kind, p0, sign, d0, d1, d2, w, use_w, tol, max_iter):  # pragma: no cover
    """(p, status, sum f^2 at p); status 1 cost, 2 step, 4 gradient test met, 0 cap, -1 NaN."""
    n = p0.size
    p = p0.copy()
    jtj = np.zeros((n, n))
    jtf = np.zeros(n)
    wcost, cost = _normal(kind, p, sign, d0, d1, d2, w, use_w, jtj, jtf)
    if not math.isfinite(wcost):
        return p, -1, cost
    diag = np.ones(n)
    for a in range(n):
        if jtj[a, a] > 0.0:
            diag[a] = math.sqrt(jtj[a, a])
    mu = 1e-3
    nu = 2.0
    h = np.zeros(n)
    pn = np.zeros(n)
    jtj_n = np.zeros((n, n))
    jtf_n = np.zeros(n)
    for _ in range(max_iter):
        if wcost <= 0.0:
            return p, 4, cost
        gmax = 0.0
        for a in range(n):
            gmax = max(gmax, abs(jtf[a]) / (diag[a] * math.sqrt(wcost)))
        if gmax <= tol:
            return p, 4, cost
        if not _damped_step(jtj, jtf, diag, mu, h):
            mu *= nu
            nu *= 2.0
            continue
        dn = 0.0
        pnorm = 0.0
        pred = 0.0
        for a in range(n):
            pn[a] = p[a] + h[a]
            dn += (diag[a] * h[a]) ** 2
            pnorm += (diag[a] * p[a]) ** 2
            pred += h[a] * (mu * diag[a] * diag[a] * h[a] - jtf[a])
        small_step = math.sqrt(dn) <= tol * math.sqrt(pnorm)
        wcost_n, cost_n = _normal(kind, pn, sign, d0, d1, d2, w, use_w, jtj_n, jtf_n)
        # actual and predicted reductions of sum w f^2 (twice MINPACK's cost, so the ratio and
        # the relative tests are the same)
        actual = wcost - wcost_n
        if pred > 0.0 and actual > 0.0 and math.isfinite(wcost_n):
            rho = actual / pred
            done = actual <= tol * wcost and pred <= tol * wcost
            p[:] = pn
            jtj[:, :] = jtj_n
            jtf[:] = jtf_n
            wcost = wcost_n
            cost = cost_n
            for a in range(n):
                if jtj[a, a] > diag[a] * diag[a]:
                    diag[a] = math.sqrt(jtj[a, a])
            mu *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
            nu = 2.0
            if done:
                return p, 1, cost
            if small_step:
                return p, 2, cost
        else:
            if small_step:
                return p, 2, cost
            mu *= nu
            nu *= 2.0
    return p, 0, cost
