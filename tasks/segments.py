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

from furnace_wall.tasks.kinds import SegmentKind
from furnace_wall.tasks.profile import Segment
from furnace_wall.tasks.segment_breaks import _BreakTests, _local_noise, _spikes
from furnace_wall.tasks.segment_classify import _Classification
from furnace_wall.tasks.segment_fits import _MIN_PLANES, _Fit, _fit_kind, _predict, _slope
from furnace_wall.tasks.segment_rules import _CleanUp

__all__ = ["segment_profile"]


@dataclass(frozen=True, slots=True)
class _Params:
    tol: float
    min_length: float
    window: float
    max_bump: float
    cylinder_slope: float
    min_turn: float
    significance: float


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
# the segmentation on cleaned planes


class _Segmenter(_BreakTests, _Classification, _CleanUp):
    """Pieces of the cleaned profile as cut indices ``[0, j1, ..., n]`` into the planes.

    Piece k holds planes ``cuts[k]:cuts[k + 1]``; ``use`` marks the planes the fits see. The
    state, the cached fits and the output are here; the break test, the classification and
    the clean-up rules are its parts (:mod:`furnace_wall.tasks.segment_breaks`,
    :mod:`furnace_wall.tasks.segment_classify`, :mod:`furnace_wall.tasks.segment_rules`)."""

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
