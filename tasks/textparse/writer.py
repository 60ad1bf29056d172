"""Point lines formatted for the PTX writer: fixed-point decimals into a preallocated ``uint8``
buffer (:func:`format_point_lines`).
"""

from __future__ import annotations

import numpy as np

from furnace_wall.tasks._jit import ngjit
from furnace_wall.tasks.textparse.codes import (
    _CR,
    _NL,
    _SP,
    ERR_OUT_OF_RANGE,
    ERR_ROUNDS_TO_ZERO,
    OK,
    PointFormatError,
    _check_buffer,
)
from furnace_wall.tasks.textparse.numbers import _INT_POW10, _POW10


@ngjit
def _n_digits(q):  # pragma: no cover - compiled
    nd = 1
    while q >= 10:
        q //= 10
        nd += 1
    return nd


@ngjit
def _put_fixed(out, pos, neg, q, decimals):  # pragma: no cover - compiled
    """Write q / 10**decimals with ``decimals`` fraction digits (and '-' when neg and q > 0)."""
    if neg and q != 0:
        out[pos] = 45
        pos += 1
    nd = _n_digits(q)
    if nd < decimals + 1:
        nd = decimals + 1
    end = pos + nd + 1
    k = end - 1
    for _ in range(decimals):
        out[k] = 48 + q % 10
        q //= 10
        k -= 1
    out[k] = 46
    k -= 1
    out[k] = 48 + q % 10
    q //= 10
    k -= 1
    while q > 0:
        out[k] = 48 + q % 10
        q //= 10
        k -= 1
    return end


@ngjit
def _put_uint(out, pos, q):  # pragma: no cover - compiled
    nd = _n_digits(q)
    k = pos + nd - 1
    out[k] = 48 + q % 10
    q //= 10
    k -= 1
    while q > 0:
        out[k] = 48 + q % 10
        q //= 10
        k -= 1
    return pos + nd


_Q_LIMIT = 4.0e18  # |value| * 10**decimals must stay below this (int64 with margin)


@ngjit
def _format_point_lines(xyz, inten, rgb, start, decimals, crlf, out):  # pragma: no cover
    """Format points ``start..`` into ``out`` until it is nearly full.

    Returns (next point, bytes written, code, bad point).
    """
    n = xyz.shape[0]
    has_rgb = rgb.shape[0] > 0
    scale = _POW10[decimals]
    line_max = 4 * (23 + decimals) + 12 + 2
    cap = out.size
    q_half = np.int64(5 * _INT_POW10[decimals - 1])  # 0.5 at this scale
    pos = 0
    p = start
    while p < n and pos + line_max <= cap:
        x = xyz[p, 0]
        y = xyz[p, 1]
        z = xyz[p, 2]
        if np.isnan(x) or np.isnan(y) or np.isnan(z):
            out[pos] = 48
            out[pos + 1] = _SP
            out[pos + 2] = 48
            out[pos + 3] = _SP
            out[pos + 4] = 48
            out[pos + 5] = _SP
            pos = _put_fixed(out, pos + 6, False, q_half, decimals)
            if has_rgb:
                out[pos] = _SP
                out[pos + 1] = 48
                out[pos + 2] = _SP
                out[pos + 3] = 48
                out[pos + 4] = _SP
                out[pos + 5] = 48
                pos += 6
        else:
            w = np.float64(inten[p])
            ax = abs(x) * scale
            ay = abs(y) * scale
            az = abs(z) * scale
            aw = abs(w) * scale
            if not (ax < _Q_LIMIT and ay < _Q_LIMIT and az < _Q_LIMIT and aw < _Q_LIMIT):
                return p, pos, ERR_OUT_OF_RANGE, p
            qx = np.int64(ax + 0.5)
            qy = np.int64(ay + 0.5)
            qz = np.int64(az + 0.5)
            if qx == 0 and qy == 0 and qz == 0:
                return p, pos, ERR_ROUNDS_TO_ZERO, p
            pos = _put_fixed(out, pos, x < 0, qx, decimals)
            out[pos] = _SP
            pos = _put_fixed(out, pos + 1, y < 0, qy, decimals)
            out[pos] = _SP
            pos = _put_fixed(out, pos + 1, z < 0, qz, decimals)
            out[pos] = _SP
            pos = _put_fixed(out, pos + 1, w < 0, np.int64(aw + 0.5), decimals)
            if has_rgb:
                for j in range(3):
                    out[pos] = _SP
                    pos = _put_uint(out, pos + 1, np.int64(rgb[p, j]))
        if crlf:
            out[pos] = _CR
            pos += 1
        out[pos] = _NL
        pos += 1
        p += 1
    return p, pos, OK, -1


def format_line_bytes(decimals: int) -> int:
    """Most bytes one point line can take at ``decimals`` (size ``out`` buffers from this)."""
    return 4 * (23 + decimals) + 12 + 2


def format_point_lines(
    xyz: np.ndarray,
    intensity: np.ndarray,
    rgb: np.ndarray | None,
    start: int,
    decimals: int,
    crlf: bool,
    out: np.ndarray,
) -> tuple[int, int]:
    """Format point lines ``xyz[start:]`` as fixed-point text into ``out`` until it is full.

    Parameters
    ----------
    xyz : (n, 3) float64 array
        Scanner-frame metres; a point with any NaN coordinate is a missing return, written
        ``0 0 0 0.5`` (intensity at ``decimals``, plus `` 0 0 0`` with rgb).
    intensity : (n,) float array
    rgb : (n, 3) uint8 array or None
    start : int
        First point to write.
    decimals : int
        Digits after the point, 1 to 12. Values are rounded half away from zero from
        ``|v| * 10**decimals`` in float64; a value that rounds to zero is written unsigned.
    crlf : bool
        CRLF line endings instead of LF.
    out : uint8 array
        Preallocated output; at least :func:`format_line_bytes` long.

    Returns
    -------
    (next, nbytes)
        The first point not written and how many bytes of ``out`` were filled.

    Raises
    ------
    PointFormatError
        A valid point whose coordinates all round to 0 (it would read back as a missing
        return), or a value that is not finite or too large for ``decimals``; ``point`` is its
        index.
    ValueError
        Arrays of the wrong shape or type, ``decimals`` or ``start`` out of range.
    """
    xyz = np.asarray(xyz)
    if xyz.ndim != 2 or xyz.shape[1] != 3 or xyz.dtype != np.float64:
        raise ValueError(f"xyz must be (n, 3) float64, not {xyz.shape} {xyz.dtype}")
    n = xyz.shape[0]
    if intensity.shape != (n,):
        raise ValueError(f"intensity must be ({n},), not {intensity.shape}")
    if rgb is None:
        rgb_arr = np.empty((0, 3), dtype=np.uint8)
    else:
        if rgb.shape != (n, 3) or rgb.dtype != np.uint8:
            raise ValueError(f"rgb must be ({n}, 3) uint8, not {rgb.shape} {rgb.dtype}")
        rgb_arr = rgb
    if not 1 <= decimals <= 12:
        raise ValueError(f"decimals must be 1 to 12, not {decimals}")
    _check_buffer(out)
    if out.size < format_line_bytes(decimals):
        raise ValueError(f"out must hold at least {format_line_bytes(decimals)} bytes")
    if not 0 <= start <= n:
        raise ValueError(f"start {start} is outside 0..{n}")
    nxt, nbytes, code, bad = _format_point_lines(
        xyz, intensity, rgb_arr, start, decimals, bool(crlf), out)
    if code == ERR_ROUNDS_TO_ZERO:
        raise PointFormatError(
            bad, f"point {bad} ({xyz[bad].tolist()}) rounds to 0 0 0 at {decimals} decimals, "
            "which reads back as a missing return")
    if code == ERR_OUT_OF_RANGE:
        raise PointFormatError(
            bad, f"point {bad} ({xyz[bad].tolist()}, intensity {float(intensity[bad])}) has a "
            f"value that is not finite or too large to write with {decimals} decimals")
    return int(nxt), int(nbytes)
