"""The ``strips`` reference surface: overlapping angular strips of cylinders/cones/tori (paper 3.2).

Strips
------
The wall is cut into K angular strips (default 16, as the paper). With the pitch
Delta = 2 pi / K, strip k is centred at theta_k = (k + 0.5) Delta and spans

    |theta - theta_k| <= (1 + overlap) Delta / 2        (wrapped, no seam at theta = 0)

so neighbouring strips overlap over ``overlap * Delta`` about the midpoint between their centres.
``overlap`` is a fraction of the pitch in (0, 1]; the default 1 makes every strip twice the pitch
wide, so every theta lies in exactly two strips (the ones whose centres bracket it) and the blend
below runs from one centre to the next. Strip indices wrap modulo K.

Fit (paper eq. 2)
-----------------
For every segment of the profile and every strip a surface of the segment's type (an offset
surface of revolution, ``furnace_wall.tasks.surfaces.nominal``) is fitted by nominal's faithful least squares
to ALL the segment's points, with weight ``weight`` (paper: w = 100) on the points inside the
strip and 1 on the others::

    argmin_s  w sum_{i in strip} d(s, p_i)^2 + sum_{i not in strip} d(s, p_i)^2

The segment's points are selected once (``select_segment_points`` with a cap of ``max_points``,
default 60 k: the strips need parameters far more precise than the noise, not every point), an
unweighted fit on them gives the warm start, and each strip's Levenberg-Marquardt starts from it:
the points are expressed about the warm start's own axis, so its parameters are exactly
nominal's initial state there, and the fitted offset is shifted back. A strip whose fit does not
converge keeps the warm start (logged). A strip's fit takes all its own selected points and
every m-th of the others with weight m instead of 1 (``others_stride``; by default m makes the two
groups about equal in number, m = 7 for K = 16): the sum over the others, and so the objective,
is eq. 2's in expectation, and the strip's own points, which set its surface, are all kept. With
K = 16 this makes a strip's fit a quarter of the selected points.

Blend (paper eq. 3)
-------------------
A point at theta lies between the centres of two neighbouring strips a and b = a + 1 (mod K).
In their overlap, with l_a the angular distance of the point from the overlap's border on a's
side (that border is strip b's edge) and l_b from the border on b's side (strip a's edge), the
difference is the paper's

    delta = (l_a delta_b + l_b delta_a) / (l_a + l_b),

where delta_a, delta_b are the normal differences to the two strips' surfaces (``difference``).
This is the reading of eq. 3 that is continuous: the weight of a strip falls linearly to 0 at its
own edge. Outside overlaps (``overlap`` < 1) a point takes its one strip's difference. At a
strip's centre the result is that strip's own difference.

``evaluate`` blends R the same way, R = w_a R_a + w_b R_b with w_b = l_a / (l_a + l_b) (a
partition of unity, continuous and periodic in theta), dR/dz = w_a R_a,z + w_b R_b,z and
dR/dtheta = w_a R_a,theta + w_b R_b,theta + (dw_b / dtheta) (R_b - R_a), so the difference the
base class computes from it agrees with ``difference`` to first order in the strips' disagreement.

Limits (as the paper's)
-----------------------
A strip is one surface of the segment's type over the segment's whole height, so strips follow
a distortion around the wall but not along a segment: for the ``paper-small`` distortion
0.10 sin(2 pi z / 6.6) sin(2 theta) over one 10 m cylinder the variation along z stays in the
differences (healthy RMS 4.9 cm against nominal's 5.1 cm), while 0.10 sin(2 theta) alone drops
from 7.1 cm (nominal) to 0.8 cm. At 0.5 m amplitude strips fail either way (17 cm).

Each strip's surface is stored as a ``furnace_wall.tasks.surfaces.revolution.segment_table``; the tables of all
strips form one (K, n_segments, 9) array evaluated by one numba kernel (segment from z with
``segment_index`` semantics, then the offset-revolution ray formula of ``revolution``).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from furnace_wall.tasks._jit import ngjit, ngjit_inline
from furnace_wall.tasks.kinds import CONE, CYLINDER
from furnace_wall.tasks.profile import Segment
from furnace_wall.tasks.surfaces.base import ReferenceSurface
from furnace_wall.tasks.surfaces.nominal import FittedSegment, fit_segment, select_segment_points
from furnace_wall.tasks.surfaces.revolution import segment_table, sincos

logger = logging.getLogger(__name__)

TWO_PI = 2.0 * math.pi
#: same clamp of z - center_z as ``Segment.radius`` and ``revolution`` (finite torus slope)
_TORUS_CLAMP = 1.0 - 1e-9


# ---------------------------------------------------------------------------------------------
# strip geometry


def strip_centers(n_strips: int) -> np.ndarray:
    """Centres theta_k = (k + 0.5) 2 pi / K of the K strips (radians)."""
    _check_layout(n_strips, 1.0)
    return (np.arange(n_strips) + 0.5) * (TWO_PI / n_strips)


def strip_members(theta_rad: np.ndarray, n_strips: int, overlap: float, strip: int) -> np.ndarray:
    """Whether each theta (radians) lies inside strip ``strip`` (its full, overlapping width).

    Parameters
    ----------
    theta_rad : array
        Angles in the map frame (radians, any range: wrapped).
    n_strips : int
        K, the number of strips.
    overlap : float
        Overlap with each neighbour as a fraction of the pitch 2 pi / K, in (0, 1].
    strip : int
        The strip's index (taken modulo K).

    Returns
    -------
    np.ndarray
        Boolean array of theta's shape.
    """
    _check_layout(n_strips, overlap)
    u = np.asarray(theta_rad, dtype=np.float64) * (n_strips / TWO_PI) - 0.5 - (strip % n_strips)
    u = np.mod(u + 0.5 * n_strips, n_strips) - 0.5 * n_strips   # centre units, in [-K/2, K/2)
    return np.abs(u) <= 0.5 * (1.0 + overlap)


def blend_weights(
    theta_rad: np.ndarray, n_strips: int, overlap: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The two strips a point is blended from and the weight of the second (eq. 3).

    Parameters
    ----------
    theta_rad : array
        Angles in the map frame (radians, any range: wrapped).
    n_strips : int
        K.
    overlap : float
        Overlap fraction of the pitch, in (0, 1].

    Returns
    -------
    a, b : int64 arrays
        Strip whose centre is at or below theta, and the next one (b = a + 1 mod K).
    w_b : float64 array
        Weight of strip b, l_a / (l_a + l_b) in the overlap, 0 or 1 outside it; strip a weighs
        1 - w_b.
    dw_b_dtheta : float64 array
        Its derivative (per radian).
    """
    _check_layout(n_strips, overlap)
    u = np.mod(np.asarray(theta_rad, dtype=np.float64), TWO_PI) * (n_strips / TWO_PI) - 0.5
    fa = np.floor(u)
    t = u - fa
    a = np.mod(fa.astype(np.int64), n_strips)
    lo = 0.5 * (1.0 - overlap)
    s = (t - lo) / overlap
    w_b = np.clip(s, 0.0, 1.0)
    dw = np.where((s > 0.0) & (s < 1.0), n_strips / (TWO_PI * overlap), 0.0)
    return a, np.mod(a + 1, n_strips), w_b, dw


def _check_layout(n_strips: int, overlap: float) -> None:
    if isinstance(n_strips, bool) or int(n_strips) != n_strips or n_strips < 2:
        raise ValueError(f"the number of strips must be an integer >= 2, got {n_strips!r}")
    if not 0.0 < float(overlap) <= 1.0:
        raise ValueError(
            f"overlap must be a fraction of the strip pitch in (0, 1], got {overlap!r}"
        )


# ---------------------------------------------------------------------------------------------
# kernels


@ngjit_inline
def _rho(tables, k, j, zi):  # pragma: no cover - compiled
    """rho and d rho / dz of strip k's segment j about its own axis at height zi."""
    kind = tables[k, j, 0]
    if kind == CYLINDER:
        rho = tables[k, j, 3]
        drho = 0.0
    elif kind == CONE:
        drho = (tables[k, j, 4] - tables[k, j, 3]) / (tables[k, j, 2] - tables[k, j, 1])
        rho = tables[k, j, 3] + drho * (zi - tables[k, j, 1])
    else:
        tube = tables[k, j, 5]
        lim = tube * _TORUS_CLAMP
        dz = min(max(zi - tables[k, j, 3], -lim), lim)
        root = np.sqrt(tube * tube - dz * dz)
        rho = tables[k, j, 4] + tables[k, j, 6] * root
        drho = -tables[k, j, 6] * dz / root
    return rho, drho


@ngjit_inline
def _ray(tables, k, j, c, s, zi):  # pragma: no cover - compiled
    """R, dR/dtheta, dR/dz of strip k's segment j at cos(theta) = c, sin(theta) = s, height zi."""
    rho, drho = _rho(tables, k, j, zi)
    a = tables[k, j, 7]
    b = tables[k, j, 8]
    p = a * c + b * s
    q = a * s - b * c
    disc = rho * rho - q * q
    if disc <= 0.0:
        return np.nan, np.nan, np.nan
    sq = np.sqrt(disc)
    r = p + sq
    return r, -q * r / sq, rho * drho / sq


@ngjit_inline
def _ray_difference(tables, k, j, c, s, zi, ri):  # pragma: no cover - compiled
    """Normal difference of (theta, zi, ri) to strip k's segment j: (r - R) / N with
    N = sqrt(1 + (R_theta / R)^2 + R_z^2) = rho sqrt(1 + rho'^2) / S (``revolution``)."""
    rho, drho = _rho(tables, k, j, zi)
    a = tables[k, j, 7]
    b = tables[k, j, 8]
    q = a * s - b * c
    disc = rho * rho - q * q
    if not disc > 0.0:
        return np.nan
    sq = np.sqrt(disc)
    return (ri - (a * c + b * s + sq)) * sq / (rho * np.sqrt(1.0 + drho * drho))


@ngjit_inline
def _locate(th, zi, tables, overlap):  # pragma: no cover - compiled
    """Segment row j, strips a and b, weight of b and its theta derivative at (th, zi)."""
    n_strips = tables.shape[0]
    n_seg = tables.shape[1]
    j = 0
    while j < n_seg - 1 and zi >= tables[0, j, 2]:
        j += 1
    if not 0.0 <= th < 2.0 * np.pi:   # the map frame's angles are; others are wrapped
        th = th % (2.0 * np.pi)
    u = th * (n_strips / (2.0 * np.pi)) - 0.5
    fa = np.floor(u)
    t = u - fa
    a = int(fa) % n_strips
    b = (a + 1) % n_strips
    sw = (t - 0.5 * (1.0 - overlap)) / overlap
    if sw <= 0.0:
        return j, a, b, 0.0, 0.0
    if sw >= 1.0:
        return j, a, b, 1.0, 0.0
    return j, a, b, sw, n_strips / (2.0 * np.pi * overlap)


@ngjit
def _strip_difference(theta, z, r, tables, overlap, out):  # pragma: no cover - compiled
    for i in range(theta.size):
        th = theta[i]
        zi = z[i]
        if not (np.isfinite(th) and np.isfinite(zi)):
            out[i] = np.nan
            continue
        j, a, b, w_b, _ = _locate(th, zi, tables, overlap)
        s, c = sincos(th)
        ri = r[i]
        acc = 0.0
        if w_b < 1.0:
            acc += (1.0 - w_b) * _ray_difference(tables, a, j, c, s, zi, ri)
        if w_b > 0.0:
            acc += w_b * _ray_difference(tables, b, j, c, s, zi, ri)
        out[i] = acc


@ngjit
def _strip_evaluate(theta, z, tables, overlap, radius, d_theta, d_z):  # pragma: no cover
    for i in range(theta.size):
        th = theta[i]
        zi = z[i]
        if not (np.isfinite(th) and np.isfinite(zi)):
            radius[i] = np.nan
            d_theta[i] = np.nan
            d_z[i] = np.nan
            continue
        j, a, b, w_b, dw = _locate(th, zi, tables, overlap)
        s, c = sincos(th)
        if w_b <= 0.0:
            radius[i], d_theta[i], d_z[i] = _ray(tables, a, j, c, s, zi)
        elif w_b >= 1.0:
            radius[i], d_theta[i], d_z[i] = _ray(tables, b, j, c, s, zi)
        else:
            ra, ta, za = _ray(tables, a, j, c, s, zi)
            rb, tb, zb = _ray(tables, b, j, c, s, zi)
            w_a = 1.0 - w_b
            radius[i] = w_a * ra + w_b * rb
            d_theta[i] = w_a * ta + w_b * tb + dw * (rb - ra)
            d_z[i] = w_a * za + w_b * zb


# ---------------------------------------------------------------------------------------------
# the surface


class StripSurface(ReferenceSurface):
    """K overlapping angular strips, each an offset cylinder/cone/torus per segment, blended."""

    method = "strips"

    def __init__(
        self,
        fitted: Sequence[Sequence[FittedSegment]],
        *,
        overlap: float = 1.0,
        weight: float = 100.0,
    ) -> None:
        """``fitted[k][j]``: strip k's surface of segment j (any order; sorted by ``z_min``)."""
        strips = [sorted(row, key=lambda f: f.segment.z_min) for row in fitted]
        _check_layout(len(strips), overlap)
        n_seg = len(strips[0])
        if n_seg == 0:
            raise ValueError("no segments")
        for k, row in enumerate(strips):
            if len(row) != n_seg:
                raise ValueError(f"strip {k} has {len(row)} segments, strip 0 has {n_seg}")
            for f, f0 in zip(row, strips[0], strict=True):
                if (f.segment.type, f.segment.z_min, f.segment.z_max) != (
                    f0.segment.type, f0.segment.z_min, f0.segment.z_max
                ):
                    raise ValueError(f"strip {k}'s segments differ from strip 0's")
        self._fitted = tuple(tuple(row) for row in strips)
        self._overlap = float(overlap)
        self._weight = float(weight)
        self._tables = np.ascontiguousarray(
            np.stack(
                [segment_table([f.segment for f in row], [f.offset_m for f in row])
                 for row in strips]
            )
        )

    # -- fitting ------------------------------------------------------------------------------

    @classmethod
    def fit(
        cls,
        theta_rad: np.ndarray,
        z_m: np.ndarray,
        r_m: np.ndarray,
        segments: Sequence[Segment],
        *,
        strips: int = 16,
        weight: float = 100.0,
        overlap: float = 1.0,
        max_points: int = 60_000,
        others_stride: int | None = None,
        outlier_m: float = 0.3,
        trim_m: float = 0.05,
        min_points: int = 50,
    ) -> StripSurface:
        """Fit every segment once per strip with the strip's points weighted (paper eq. 2).

        Parameters
        ----------
        theta_rad, z_m, r_m : 1-D float64 arrays of equal length
            Section points in the map frame (radians, metres, metres).
        segments : sequence of Segment
            The initial segments (``furnace_wall.tasks.profile``), about the map axis.
        strips : int
            K, the number of strips (>= 2).
        weight : float
            w, the weight of a strip's own points (the others weigh 1); >= 1.
        overlap : float
            Overlap of neighbouring strips as a fraction of the pitch 2 pi / K, in (0, 1]
            (1: every theta lies in exactly two strips).
        max_points : int
            Points per segment the fits use at most (a deterministic stride,
            :func:`~furnace_wall.tasks.surfaces.nominal.select_segment_points`).
        others_stride : int, optional
            A strip's fit uses all its own selected points and every m-th of the others with
            weight m (eq. 2 in expectation); None: m = round(others / own), so both halves are
            about equal (K = 16, overlap 1: m = 7); 1: exactly eq. 2 on all selected points.
        outlier_m, trim_m, min_points
            Point selection and the minimum point count, as in
            :func:`~furnace_wall.tasks.surfaces.nominal.fit_segment`.

        Returns
        -------
        StripSurface
        """
        _check_layout(strips, overlap)
        if others_stride is not None and (int(others_stride) != others_stride
                                          or others_stride < 1):
            raise ValueError(f"others_stride must be a positive integer, got {others_stride!r}")
        if not (math.isfinite(weight) and weight >= 1.0):
            raise ValueError(f"the strip weight must be finite and >= 1, got {weight!r}")
        theta = np.asarray(theta_rad, dtype=np.float64)
        z = np.asarray(z_m, dtype=np.float64)
        r = np.asarray(r_m, dtype=np.float64)
        segs = sorted(segments, key=lambda s: s.z_min)
        if not segs:
            raise ValueError("no segments")
        columns = [
            _fit_segment_strips(
                theta, z, r, seg, strips, float(weight), float(overlap),
                max_points=max_points, others_stride=others_stride, outlier_m=outlier_m,
                trim_m=trim_m, min_points=min_points,
            )
            for seg in segs
        ]
        fitted = [[col[k] for col in columns] for k in range(strips)]
        return cls(fitted, overlap=overlap, weight=weight)

    # -- evaluation ---------------------------------------------------------------------------

    def evaluate(
        self, theta_rad: np.ndarray, z_m: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Blended R (metres), dR/dtheta (metres per radian, with the weights' derivative) and
        dR/dz (unitless); NaN where an input is NaN or a blended strip's ray misses."""
        theta, z, shape = _flat_pair(theta_rad, z_m)
        radius = np.empty(theta.size)
        d_theta = np.empty(theta.size)
        d_z = np.empty(theta.size)
        _strip_evaluate(theta, z, self._tables, self._overlap, radius, d_theta, d_z)
        return radius.reshape(shape), d_theta.reshape(shape), d_z.reshape(shape)

    def difference(self, theta_rad: np.ndarray, z_m: np.ndarray, r_m: np.ndarray) -> np.ndarray:
        """Signed normal difference (metres, positive = wearing), blended by paper eq. 3.

        Parameters
        ----------
        theta_rad, z_m, r_m : arrays
            Points in the map frame (radians, metres, metres); they broadcast.

        Returns
        -------
        np.ndarray
            delta = (l_a delta_b + l_b delta_a) / (l_a + l_b) of the two strips at each point
            (see the module docstring), NaN where an input is NaN or a ray misses.
        """
        theta, z, r = np.broadcast_arrays(
            np.asarray(theta_rad, dtype=np.float64),
            np.asarray(z_m, dtype=np.float64),
            np.asarray(r_m, dtype=np.float64),
        )
        shape = theta.shape
        out = np.empty(theta.size)
        _strip_difference(
            np.ascontiguousarray(theta).reshape(-1),
            np.ascontiguousarray(z).reshape(-1),
            np.ascontiguousarray(r).reshape(-1),
            self._tables,
            self._overlap,
            out,
        )
        return out.reshape(shape)

    # -- parameters ---------------------------------------------------------------------------

    def to_params(self) -> dict[str, Any]:
        """``{"method": "strips", "strips": K, "overlap": f, "weight": w, "surfaces": [[...]]}``
        with ``surfaces[k][j]`` strip k's ``FittedSegment.to_dict()`` of segment j."""
        return {
            "method": self.method,
            "strips": self.n_strips,
            "overlap": self._overlap,
            "weight": self._weight,
            "surfaces": [[f.to_dict() for f in row] for row in self._fitted],
        }

    @classmethod
    def from_params(cls, params: Mapping[str, Any]) -> StripSurface:
        """Rebuild from :meth:`to_params` output."""
        if params.get("method", cls.method) != cls.method:
            raise ValueError(f"parameters are for method {params.get('method')!r}, not strips")
        rows = params["surfaces"]
        if int(params.get("strips", len(rows))) != len(rows):
            raise ValueError(f"parameters say {params['strips']} strips but hold {len(rows)}")
        return cls(
            [[FittedSegment.from_dict(d) for d in row] for row in rows],
            overlap=float(params.get("overlap", 1.0)),
            weight=float(params.get("weight", 100.0)),
        )

    # -- properties ---------------------------------------------------------------------------

    @property
    def n_strips(self) -> int:
        """K."""
        return len(self._fitted)

    @property
    def overlap(self) -> float:
        """Overlap of neighbouring strips, fraction of the pitch 2 pi / K."""
        return self._overlap

    @property
    def weight(self) -> float:
        """w of paper eq. 2."""
        return self._weight

    @property
    def fitted(self) -> tuple[tuple[FittedSegment, ...], ...]:
        """``fitted[k][j]``: strip k's fitted segment j (bottom to top)."""
        return self._fitted

    @property
    def centers_rad(self) -> np.ndarray:
        """Strip centres theta_k (radians)."""
        return strip_centers(self.n_strips)


# ---------------------------------------------------------------------------------------------
# helpers


def _fit_segment_strips(
    theta: np.ndarray,
    z: np.ndarray,
    r: np.ndarray,
    seg: Segment,
    n_strips: int,
    weight: float,
    overlap: float,
    *,
    max_points: int,
    others_stride: int | None,
    outlier_m: float,
    trim_m: float,
    min_points: int,
) -> list[FittedSegment]:
    """One segment's K strip surfaces: select once, warm-start fit, then K weighted fits."""
    idx = select_segment_points(
        theta, z, r, seg, outlier_m=outlier_m, trim_m=trim_m, max_points=max_points
    )
    th, zz, rr = theta[idx], z[idx], r[idx]
    start = fit_segment(th, zz, rr, seg, select=False, min_points=min_points)
    if not start.converged:
        # too few points (or no convergence): every strip keeps the start, as nominal would
        return [start] * n_strips
    # the points about the warm start's own axis: there its parameters are fit_segment's start
    a0, b0 = start.offset_m
    x = rr * np.cos(th) - a0
    y = rr * np.sin(th) - b0
    th_own = np.mod(np.arctan2(y, x), TWO_PI)
    r_own = np.hypot(x, y)
    out = []
    for k in range(n_strips):
        inside = strip_members(th, n_strips, overlap, k)
        use, w = _strip_sample(inside, weight, others_stride, k)
        f = fit_segment(
            th_own[use], zz[use], r_own[use], start.segment, w, select=False,
            min_points=min_points,
        )
        if not f.converged:
            logger.warning(
                "strip %d of segment %s [%.3f, %.3f) m did not converge; keeping the "
                "unweighted fit", k, seg.type, seg.z_min, seg.z_max,
            )
            out.append(start)
            continue
        offset = (f.offset_m[0] + a0, f.offset_m[1] + b0)
        out.append(FittedSegment(f.segment, offset, f.rms_m, f.n_points, True))
    return out


def _strip_sample(
    inside: np.ndarray, weight: float, others_stride: int | None, k: int
) -> tuple[np.ndarray, np.ndarray]:
    """Indices and weights of one strip's fit: all its own points (weight w), every m-th of the
    others (weight m), so the objective is eq. 2's in expectation at a fraction of the cost."""
    own = np.flatnonzero(inside)
    others = np.flatnonzero(~inside)
    if others_stride is None:
        m = max(1, int(round(others.size / max(own.size, 1))))
    else:
        m = int(others_stride)
    if m > 1:
        others = others[k % m :: m]
    use = np.concatenate([own, others])
    w = np.concatenate([np.full(own.size, weight), np.full(others.size, float(m))])
    return use, w


def _flat_pair(
    theta_rad: np.ndarray, z_m: np.ndarray
) -> tuple[np.ndarray, np.ndarray, tuple[int, ...]]:
    theta, z = np.broadcast_arrays(
        np.asarray(theta_rad, dtype=np.float64), np.asarray(z_m, dtype=np.float64)
    )
    return (
        np.ascontiguousarray(theta).reshape(-1),
        np.ascontiguousarray(z).reshape(-1),
        theta.shape,
    )

