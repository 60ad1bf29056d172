"""Classification of a piece of the profile for the segmentation
(:mod:`furnace_wall.tasks.segments`, step 3): torus, cylinder or cone, from its own fits and
those of its straight neighbours (:class:`_Classification`, a part of the segmenter).
"""

from __future__ import annotations

import numpy as np

from furnace_wall.tasks.kinds import SegmentKind
from furnace_wall.tasks.segment_fits import (
    _MIN_PLANES,
    _arc_eval,
    _arc_slope,
    _best_hinge,
    _best_kink,
    _Fit,
    _tangent_fit,
)

#: chi-square worth of the one parameter a kink (two free lines) has more than a line and a
#: tangent arc: a smooth bend is preferred unless the kink fits better by more than this
_KINK_PARAM_CHI2 = 2.0
#: the straight neighbour of a torus is fitted over this many windows next to it
_LINE_SIDE_WINDOWS = 2.0


class _Classification:
    """The type and model of a piece in its context (a part of the segmenter)."""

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
