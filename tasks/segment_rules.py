"""Clean-up rules of the segmentation (:mod:`furnace_wall.tasks.segments`, step 3), applied in
rounds until nothing changes: onsets snapped to tangent points, bumps removed, short pieces
absorbed, neighbours merged, borders refined (:class:`_CleanUp`, a part of the segmenter).
"""

from __future__ import annotations

import numpy as np

from furnace_wall.tasks.kinds import SegmentKind
from furnace_wall.tasks.segment_classify import _KINK_PARAM_CHI2
from furnace_wall.tasks.segment_fits import (
    _MIN_PLANES,
    _best_kink,
    _Fit,
    _fit_arc,
    _fit_line,
    _predict,
    _tangent_fit,
)

_MAX_ROUNDS = 30


_KIND_OF_TYPE = {SegmentKind.CYLINDER: "const", SegmentKind.CONE: "line", SegmentKind.TORUS: "arc"}


class _CleanUp:
    """The clean-up rounds of step 3 on the cut indices (a part of the segmenter)."""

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
