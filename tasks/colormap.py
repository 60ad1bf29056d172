"""The paper's difference-map colours: blue scaffolding, green healthy, red wearing, as RGBA.

A diverging map of 257 levels (so 0 has its own entry) built once from five colour stops,
blue (-vmax) -> cyan -> green (0) -> yellow -> red (+vmax), linearly interpolated; values past
+-vmax take the end colours; NaN is fully transparent. ``colorize`` quantises a difference to its
level and copies the entry (one numba pass, far under the tile server's budget a tile:
``benchmarks/bench_tiles.py``).
"""

from __future__ import annotations

import numpy as np

from furnace_wall.tasks._jit import ngjit

__all__ = ["COLOR_STOPS", "N_LEVELS", "colorize", "lookup_table"]

#: (position in [-1, 1] as a fraction of vmax, (R, G, B)) colour stops
COLOR_STOPS: tuple[tuple[float, tuple[int, int, int]], ...] = (
    (-1.0, (0, 40, 255)),  # scaffolding: blue
    (-0.5, (0, 190, 255)),  # cyan-ish
    (0.0, (20, 200, 40)),  # healthy: green
    (0.5, (255, 220, 0)),  # yellow-ish
    (1.0, (255, 0, 0)),  # wearing: red
)

#: number of colour levels over [-vmax, vmax]; level (N_LEVELS - 1) / 2 is exactly 0
N_LEVELS = 257


def lookup_table() -> np.ndarray:
    """The (N_LEVELS + 1, 4) uint8 RGBA table: levels over [-vmax, vmax], then a transparent NaN."""
    pos = np.array([p for p, _ in COLOR_STOPS])
    rgb = np.array([c for _, c in COLOR_STOPS], dtype=np.float64)
    x = np.linspace(-1.0, 1.0, N_LEVELS)
    lut = np.zeros((N_LEVELS + 1, 4), dtype=np.uint8)
    for k in range(3):
        lut[:N_LEVELS, k] = np.rint(np.interp(x, pos, rgb[:, k])).astype(np.uint8)
    lut[:N_LEVELS, 3] = 255
    lut[N_LEVELS] = (0, 0, 0, 0)
    return lut


_LUT = lookup_table()


@ngjit
def _colorize(flat, scale, lut, out):  # pragma: no cover - compiled
    half = (lut.shape[0] - 2) / 2.0  # 128 for 257 levels
    nan_level = lut.shape[0] - 1
    for i in range(flat.shape[0]):
        v = flat[i]
        if v != v:
            k = nan_level
        else:
            x = v * scale
            if x > 1.0:
                x = 1.0
            elif x < -1.0:
                x = -1.0
            k = int(np.floor((x + 1.0) * half + 0.5))
        out[i, 0] = lut[k, 0]
        out[i, 1] = lut[k, 1]
        out[i, 2] = lut[k, 2]
        out[i, 3] = lut[k, 3]


def colorize(diff_m: np.ndarray, *, vmax_m: float = 0.05) -> np.ndarray:
    """Colour a difference map: RGBA uint8, red = wearing, green = healthy, blue = scaffolding.

    Parameters
    ----------
    diff_m : ndarray
        Signed differences, metres (any shape, usually 2-D (rows, cols)); NaN = not observed.
    vmax_m : float
        The difference (metres) that gets the full red (+vmax_m) or blue (-vmax_m); values
        beyond are clipped.

    Returns
    -------
    ndarray
        ``diff_m.shape + (4,)`` uint8 RGBA, alpha 255 where observed and 0 where NaN.
    """
    if not (np.isfinite(vmax_m) and vmax_m > 0):
        raise ValueError(f"vmax_m must be positive, got {vmax_m!r}")
    d = np.asarray(diff_m)
    if d.dtype != np.float32 and d.dtype != np.float64:
        d = d.astype(np.float64)
    flat = np.ascontiguousarray(d).reshape(-1)
    out = np.empty((flat.shape[0], 4), dtype=np.uint8)
    _colorize(flat, 1.0 / float(vmax_m), _LUT, out)
    return out.reshape(d.shape + (4,))
