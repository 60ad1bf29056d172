"""Cleaning and break detection of the segmentation (:mod:`furnace_wall.tasks.segments`, steps
1 and 2): the local noise of a profile, its spikes, and the break test at a border between two
planes (:class:`_BreakTests`, a part of the segmenter).
"""

from __future__ import annotations

import numpy as np

from furnace_wall.tasks._jit import ngjit
from furnace_wall.tasks.segment_fits import _MIN_PLANES

_NOISE_WINDOW_M = 2.0  # half-width of the running median giving the local noise
_SIGMA_FLOOR_M = 5e-4  # the local noise is never taken below this
_SPIKE_NEIGHBOURS = 4  # planes each side whose line a spike disagrees with


def _local_noise(z: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Per-plane noise standard deviation (metres): running medians of normalised third
    divided differences, which a quadratic trend (a kink, the curvature of a fillet) hardly
    affects."""
    n = z.size
    e = np.full(n, np.nan)
    if n >= 4:
        zs = np.stack([z[:-3], z[1:-2], z[2:-1], z[3:]])  # 4 consecutive planes
        rs = np.stack([r[:-3], r[1:-2], r[2:-1], r[3:]])
        c = np.ones_like(zs)
        for k in range(4):
            for m in range(4):
                if m != k:
                    c[k] /= zs[k] - zs[m]
        c /= np.sqrt((c * c).sum(axis=0))
        e[1:-2] = np.abs((c * rs).sum(axis=0))
    lo = np.searchsorted(z, z - _NOISE_WINDOW_M, "left")
    hi = np.searchsorted(z, z + _NOISE_WINDOW_M, "right")
    sigma = 1.4826 * _window_medians(e, lo, hi, 3)
    if not np.any(np.isfinite(sigma)):
        sigma[:] = _SIGMA_FLOOR_M
    else:
        fill = np.nanmedian(sigma)
        sigma = np.where(np.isfinite(sigma), sigma, fill)
    return np.maximum(sigma, _SIGMA_FLOOR_M)


@ngjit
def _window_medians(e, lo, hi, min_count):  # pragma: no cover - compiled
    """The median of the finite values of ``e[lo[i]:hi[i]]`` for every i; NaN where fewer
    than ``min_count`` (one numpy median a plane was a sixth of the segmentation's time)."""
    out = np.empty(lo.size)
    buf = np.empty(e.size)
    for i in range(lo.size):
        m = 0
        for j in range(lo[i], hi[i]):
            if np.isfinite(e[j]):
                buf[m] = e[j]
                m += 1
        if m < min_count:
            out[i] = np.nan
            continue
        for j in range(1, m):  # insertion sort: a window holds ~80 values
            v = buf[j]
            k = j - 1
            while k >= 0 and buf[k] > v:
                buf[k + 1] = buf[k]
                k -= 1
            buf[k + 1] = v
        h = m // 2
        out[i] = buf[h] if m % 2 else (buf[h - 1] + buf[h]) / 2
    return out


def _spikes(z: np.ndarray, r: np.ndarray, sigma: np.ndarray, tol: float) -> np.ndarray:
    """Planes whose radius departs from the (Theil-Sen) lines through their neighbours on both
    sides by more than ``max(6 sigma, 3 tol)``."""
    n = z.size
    bad = np.zeros(n, dtype=bool)
    limits = np.maximum(6.0 * sigma, 3.0 * tol)
    # cheap screen: the median of the linear interpolations between pairs of neighbours (one
    # below, one above, up to 3 planes away); only planes far from it (and the end planes) get
    # the robust test below
    preds = []
    for da in range(1, 4):
        for db in range(1, 4):
            p = np.full(n, np.nan)
            if n > da + db:
                i = np.arange(da, n - db)
                t = (z[i] - z[i - da]) / (z[i + db] - z[i - da])
                p[i] = (1 - t) * r[i - da] + t * r[i + db]
            preds.append(p)
    stack = np.stack(preds)
    some = np.any(np.isfinite(stack), axis=0)
    screen = np.full(n, np.nan)
    if np.any(some):
        screen[some] = np.nanmedian(stack[:, some], axis=0)
    check = ~(np.abs(r - screen) <= 0.5 * limits)
    check[:3] = True
    check[-3:] = True
    for i in np.flatnonzero(check):
        # a spike disagrees with the lines through its nearest neighbours on *both* sides (a
        # step in the wall agrees with one side); an end plane has one side, and 3 times the
        # limit for it
        sides = [side for side in (np.arange(max(0, i - _SPIKE_NEIGHBOURS), i),
                                   np.arange(i + 1, min(n, i + 1 + _SPIKE_NEIGHBOURS)))
                 if side.size >= 2]
        limit = limits[i] * (1.0 if len(sides) == 2 else 3.0)
        bad[i] = bool(sides) and all(
            abs(r[i] - _theil_sen_at(z[side], r[side], z[i])) > limit for side in sides)
    return bad


def _theil_sen_at(u: np.ndarray, v: np.ndarray, at: float) -> float:
    """The Theil-Sen line through (u, v) (distinct u), evaluated at ``at``."""
    iu, ju = np.triu_indices(u.size, 1)
    slope = float(np.median((v[ju] - v[iu]) / (u[ju] - u[iu])))
    return float(np.median(v - slope * (u - at)))


class _BreakTests:
    """The break test of step 2 and the breaks of a profile (a part of the segmenter)."""

    def split_stats(self, lo: int, j: int, hi: int) -> tuple[float, float]:
        """(RMS excess in metres, chi-square excess) of one line over planes [lo, hi) against
        one line over [lo, j) and one over [j, hi)."""
        fl, fr, fb = self.fit(lo, j, "line"), self.fit(j, hi, "line"), self.fit(lo, hi, "line")
        if fl is None or fr is None or fb is None:
            return 0.0, 0.0
        excess_u = max(fb.sse_u - fl.sse_u - fr.sse_u, 0.0)
        excess_w = max(fb.sse_w - fl.sse_w - fr.sse_w, 0.0)
        return float(np.sqrt(excess_u / fb.n)), float(excess_w)

    def break_score(self, a: int, j: int, b: int) -> float:
        """The break statistic of cut j using planes in [a, b): the RMS excess of one line over
        the planes within ``W`` either side (in units of ``tol``), 0 unless significant."""
        prm = self.prm
        zb = self.zcut(j)
        lo, hi = self.below(zb - prm.window, a), self.above(zb + prm.window, b)
        if self.usable(lo, j) < _MIN_PLANES or self.usable(j, hi) < _MIN_PLANES:
            return 0.0
        d, chi = self.split_stats(lo, j, hi)
        return d / prm.tol if chi >= prm.significance else 0.0

    def is_break(self, a: int, j: int, b: int) -> bool:
        """Whether cut j (between pieces [a, j) and [j, b)) passes the break test of step 2."""
        zb = self.zcut(j)
        lo, hi = self.below(zb - self.prm.window, a), self.above(zb + self.prm.window, b)
        if self.usable(lo, j) < _MIN_PLANES or self.usable(j, hi) < _MIN_PLANES:
            return True  # cannot tell: keep the border
        return self.break_score(a, j, b) >= 1.0

    def detect_breaks(self) -> list[int]:
        prm = self.prm
        n = self.z.size
        score = np.zeros(n + 1)
        for j in range(1, n):
            sc = self.break_score(0, j, n)
            if sc >= 1.0:
                score[j] = sc
        self._cache.clear()
        # local maxima of the statistic within min_length, kept at least min_length apart
        cuts: list[int] = []
        for j in np.argsort(-score, kind="stable"):
            if score[j] <= 0:
                break
            near = np.abs(self._zc - self._zc[j]) <= prm.min_length
            if score[j] < score[near].max():
                continue
            if all(abs(self._zc[j] - self._zc[c]) >= prm.min_length for c in cuts):
                cuts.append(int(j))
        return [0, *sorted(cuts), n]
