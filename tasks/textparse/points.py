"""Point lines of one chunk parsed: ``x y z intensity [r g b]`` per line, transformed to world
coordinates (and float32 offsets), missing returns marked (:func:`parse_point_lines`,
:func:`parse_leading_point_lines`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from furnace_wall.tasks._jit import ngjit, ngjit_inline
from furnace_wall.tasks.textparse.codes import (
    _CR,
    _NL,
    _SP,
    _TAB,
    ERR_COLOUR,
    ERR_LINE_COUNT,
    ERR_NOT_FINITE,
    ERR_VALUE_COUNT,
    OK,
    TextParseError,
    _check_buffer,
    _token,
    _token_message,
)
from furnace_wall.tasks.textparse.numbers import (
    _MAX_DIGITS,
    _POW10,
    _TWO53,
    _is_space,
    _parse_number,
    _scale10,
)


@ngjit
def _token_start(buf, line_start, k):  # pragma: no cover - compiled
    """Byte position of the k-th (0-based) token of the line starting at ``line_start``."""
    n = buf.size
    i = line_start
    j = -1
    while i < n and buf[i] != _NL:
        if _is_space(buf[i]):
            i += 1
            continue
        j += 1
        if j == k:
            return i
        while i < n and not _is_space(buf[i]):
            i += 1
    return line_start


@ngjit
def _count_tokens(buf, line_start):  # pragma: no cover - compiled
    """Number of whitespace-separated tokens on the line starting at ``line_start``."""
    n = buf.size
    i = line_start
    k = 0
    while i < n and buf[i] != _NL:
        if _is_space(buf[i]):
            i += 1
            continue
        k += 1
        while i < n and not _is_space(buf[i]):
            i += 1
    return k


@ngjit_inline
def _at(buf, i):  # pragma: no cover - compiled
    """``buf[i]`` for an ``i`` known not to be negative, read through an unsigned index (numba
    tests a signed one for a negative value, which wraps round, before every load)."""
    return buf[np.uint64(i)]


@ngjit_inline
def _is_blank(c):  # pragma: no cover - compiled
    """Space, tab or CR: what separates the values of a line."""
    return c == _SP or c == _TAB or c == _CR


@ngjit
def _parse_point_lines(buf, n_lines, n_values, m, xyz, inten, rgb, o, off,
                       open_end):  # pragma: no cover
    """Parse ``n_lines`` point lines of ``n_values`` values each, to world coordinates; with
    ``off`` of n_lines rows, also to float32 offsets from ``o``, and xyz then ``o + off``, or
    to the offsets alone where ``xyz`` has no rows.

    Returns (lines parsed, code, line index, byte position, count): on error, ``line index`` is
    the 0-based line, ``byte position`` the start of the bad token (or line) and ``count`` the
    number of values found on the line (ERR_VALUE_COUNT) or the value index (ERR_NOT_FINITE,
    ERR_COLOUR). With ``open_end`` the text may hold more or fewer lines than ``n_lines``: the
    kernel stops after ``n_lines`` or where the text ends, whichever comes first, and returns
    (lines parsed, OK, 0, the byte after the last line parsed, 0). The plain-decimal fast
    path of :func:`_parse_token` is written out inline here (a separate call is slower:
    ``benchmarks/bench_ingest.py``); other tokens go to :func:`_parse_number`.

    The bytes are read with :func:`_at`: ``i`` only grows from 0, and an unsigned index spares
    numba's test for a negative one (which wraps round) at every byte.

    ``buf`` must be empty or end with LF (:func:`parse_point_lines` sees to it): a run of
    digits or of blanks then always ends inside it, so those loops test no bound; a token of more than
    ``_MAX_DIGITS`` digits, whose integer wraps round in the loop, goes to the slow path.
    """
    n = buf.size
    i = 0
    vals = np.empty(8)
    m00, m01, m02 = m[0, 0], m[0, 1], m[0, 2]
    m10, m11, m12 = m[1, 0], m[1, 1], m[1, 2]
    m20, m21, m22 = m[2, 0], m[2, 1], m[2, 2]
    m30, m31, m32 = m[3, 0], m[3, 1], m[3, 2]
    quantize = off.shape[0] == n_lines and n_lines > 0
    world = xyz.shape[0] == n_lines
    o0, o1, o2 = o[0], o[1], o[2]
    for line in range(n_lines):
        if i >= n:
            if open_end:
                return line, OK, 0, i, 0
            return line, ERR_LINE_COUNT, line, i, 0
        line_start = i
        for k in range(n_values):
            while _is_blank(_at(buf, i)):
                i += 1
            if _at(buf, i) == _NL:
                return line, ERR_VALUE_COUNT, line, line_start, k
            tok = i
            neg = False
            c = _at(buf, i)
            if c == 45:
                neg = True
                i += 1
            elif c == 43:
                i += 1
            q = np.int64(0)
            s0 = i
            while True:
                dg = np.uint64(_at(buf, i)) - np.uint64(48)  # a byte below '0' wraps above 9
                if dg > np.uint64(9):
                    break
                q = q * 10 + np.int64(dg)
                i += 1
            nd = i - s0
            f = 0
            if _at(buf, i) == 46:
                i += 1
                s1 = i
                while True:
                    dg = np.uint64(_at(buf, i)) - np.uint64(48)
                    if dg > np.uint64(9):
                        break
                    q = q * 10 + np.int64(dg)
                    i += 1
                f = i - s1
                nd += f
            # as in _parse_token, more than _MAX_DIGITS digits (a 19th overflows) end the fast
            # path
            if nd == 0 or nd > _MAX_DIGITS or not (_is_blank(_at(buf, i)) or _at(buf, i) == _NL):
                v, i, code = _parse_number(buf, tok, n)
                if code != OK:
                    return line, code, line, tok, k
                vals[k] = v
                continue
            if q <= _TWO53 and f <= 22:
                v = np.float64(q) / _POW10[f]
            else:
                v = _scale10(q, -f)
            vals[k] = -v if neg else v
        # the rest of the line must be blank
        while i < n and _is_blank(_at(buf, i)):
            i += 1
        if i < n:
            if _at(buf, i) != _NL:
                return line, ERR_VALUE_COUNT, line, line_start, _count_tokens(buf, line_start)
            i += 1
        x = vals[0]
        y = vals[1]
        z = vals[2]
        for j in range(4):
            if not np.isfinite(vals[j]):
                return line, ERR_NOT_FINITE, line, _token_start(buf, line_start, j), j
        if n_values == 7:
            for j in range(4, 7):
                if not (vals[j] >= 0.0 and vals[j] <= 255.0):
                    return line, ERR_COLOUR, line, _token_start(buf, line_start, j), j
        if x == 0.0 and y == 0.0 and z == 0.0:
            if world:
                xyz[line, 0] = np.nan
                xyz[line, 1] = np.nan
                xyz[line, 2] = np.nan
            if quantize:
                off[line, 0] = np.nan
                off[line, 1] = np.nan
                off[line, 2] = np.nan
            inten[line] = np.nan
            if n_values == 7:
                rgb[line, 0] = 0
                rgb[line, 1] = 0
                rgb[line, 2] = 0
        else:
            wx = x * m00 + y * m10 + z * m20 + m30
            wy = x * m01 + y * m11 + z * m21 + m31
            wz = x * m02 + y * m12 + z * m22 + m32
            if quantize:
                fx = np.float32(wx - o0)
                fy = np.float32(wy - o1)
                fz = np.float32(wz - o2)
                off[line, 0] = fx
                off[line, 1] = fy
                off[line, 2] = fz
                wx = np.float64(fx) + o0
                wy = np.float64(fy) + o1
                wz = np.float64(fz) + o2
            if world:
                xyz[line, 0] = wx
                xyz[line, 1] = wy
                xyz[line, 2] = wz
            inten[line] = vals[3]
            if n_values == 7:
                rgb[line, 0] = np.uint8(np.int64(vals[4] + 0.5))
                rgb[line, 1] = np.uint8(np.int64(vals[5] + 0.5))
                rgb[line, 2] = np.uint8(np.int64(vals[6] + 0.5))
    if open_end:
        return n_lines, OK, 0, i, 0
    # past the last line: only whitespace may remain
    while i < n and _is_space(_at(buf, i)):
        i += 1
    if i < n:
        return n_lines, ERR_LINE_COUNT, n_lines, i, 0
    return n_lines, OK, 0, 0, 0


@dataclass(frozen=True, slots=True, eq=False)
class ParsedPoints:
    """Point lines parsed to world coordinates (flat: one entry per line, in file order)."""

    #: (n, 3) float64 world metres, NaN for missing returns (None: the offsets alone, asked for)
    xyz: np.ndarray | None
    intensity: np.ndarray  #: (n,) float32, NaN for missing returns
    rgb: np.ndarray | None  #: (n, 3) uint8 with 7 values a line, else None
    offsets: np.ndarray | None = None  #: (n, 3) float32 metres from ``origin``, when asked


def empty_points(n_lines: int, n_values: int, offsets: bool = False, *,
                 world: bool = True) -> ParsedPoints:
    """Uninitialised arrays for ``n_lines`` points, for :func:`parse_point_lines` ``into``;
    without ``world``, no xyz (the points as offsets alone: ``offsets`` must be asked for)."""
    if n_values not in (4, 7):
        raise ValueError(f"n_values must be 4 or 7, not {n_values}")
    if not (world or offsets):
        raise ValueError("points without world coordinates need offsets")
    return ParsedPoints(
        np.empty((n_lines, 3), dtype=np.float64) if world else None,
        np.empty(n_lines, dtype=np.float32),
        np.empty((n_lines, 3), dtype=np.uint8) if n_values == 7 else None,
        np.empty((n_lines, 3), dtype=np.float32) if offsets else None)


def parse_point_lines(
    buf: np.ndarray, n_lines: int, n_values: int, matrix: np.ndarray,
    origin: np.ndarray | None = None, *, into: tuple[ParsedPoints, int] | None = None,
) -> ParsedPoints:
    """Parse exactly ``n_lines`` PTX point lines and map them to world coordinates.

    Parameters
    ----------
    buf : uint8 array
        The text of the lines (LF or CRLF endings; the last may lack one; whitespace may follow).
    n_lines : int
        How many lines ``buf`` must hold.
    n_values : int
        4 (x y z intensity) or 7 (x y z intensity r g b) values on every line.
    matrix : (4, 4) array
        Registration matrix: world = [x y z 1] . matrix (metres).
    origin : (3,) array, optional
        Also give each point as float32 metres from ``origin`` (``offsets``: the world point
        minus ``origin`` in float64, rounded to float32), and ``xyz`` as those offsets make it
        again (``origin + float64(offset)``), in the same pass.

    into : (ParsedPoints, int), optional
        Arrays of :func:`empty_points` (with offsets where ``origin`` is given) and the row
        of the first line: the lines are parsed into rows ``[row, row + n_lines)`` of them, so
        a long run of lines can be parsed piece by piece as its bytes arrive.

    Returns
    -------
    ParsedPoints
        A point with x = y = z = 0 is a missing return: xyz and intensity NaN, rgb 0. With
        ``into``, its arrays (all rows).

    Raises
    ------
    TextParseError
        With the 0-based line index and what is wrong: a token that is not a number, a
        control byte, a wrong number of values, a non-finite value, a colour outside 0..255, or
        more or fewer lines than ``n_lines``.
    """
    _check_buffer(buf)
    if buf.size and buf[-1] != _NL:
        # the kernel's loops rely on a final LF (the last line of a file may lack one): the
        # same text with one, which ends a line as the end of the text does
        buf = np.concatenate([buf, np.array([_NL], dtype=np.uint8)])
    out = _parse_into(buf, n_lines, n_values, matrix, origin, into, False)[0]
    return out


def parse_leading_point_lines(
    buf: np.ndarray, n_lines: int, n_values: int, matrix: np.ndarray,
    origin: np.ndarray | None = None, *, into: tuple[ParsedPoints, int],
) -> tuple[int, int]:
    """Parse the first ``n_lines`` point lines of ``buf``, or all it holds when fewer.

    For text whose length is not known beforehand (a run of columns read from where the one
    before ended): as :func:`parse_point_lines` into ``into``'s rows ``[row, row + n_lines)``,
    except that ``buf`` may go on past the lines wanted or end before them.

    Parameters
    ----------
    buf : uint8 array
        Whole lines: empty or ending with LF.

    Returns
    -------
    (lines, nbytes)
        How many lines were parsed and the bytes they take from the start of ``buf``: ``buf``
        holds fewer than ``n_lines`` when ``nbytes == buf.size`` and ``lines < n_lines``.

    Raises
    ------
    TextParseError
        As :func:`parse_point_lines`, except for the line count.
    """
    _check_buffer(buf)
    if buf.size and buf[-1] != _NL:
        raise ValueError("the text must end with a whole line (LF)")
    _, done, pos = _parse_into(buf, n_lines, n_values, matrix, origin, into, True)
    return done, pos


def _parse_into(buf: np.ndarray, n_lines: int, n_values: int, matrix: np.ndarray,
                origin: np.ndarray | None, into: tuple[ParsedPoints, int] | None,
                open_end: bool) -> tuple[ParsedPoints, int, int]:
    """Check the arguments and run the kernel: (arrays, lines parsed, byte after them)."""
    if n_values not in (4, 7):
        raise ValueError(f"n_values must be 4 or 7, not {n_values}")
    if n_lines < 0:
        raise ValueError(f"n_lines must be >= 0, not {n_lines}")
    m = np.ascontiguousarray(matrix, dtype=np.float64)
    if m.shape != (4, 4):
        raise ValueError(f"matrix must be 4 x 4, not {m.shape}")
    out, row = (empty_points(n_lines, n_values, origin is not None), 0) if into is None else into
    if (out.rgb is not None) != (n_values == 7) or (out.offsets is not None) != (origin is not None):
        raise ValueError("the arrays given do not match n_values and origin")
    size = out.intensity.shape[0]
    if not 0 <= row <= size - n_lines:
        raise ValueError(f"rows [{row}, {row + n_lines}) are outside the {size} given")
    rows = slice(row, row + n_lines)
    xyz = out.xyz[rows] if out.xyz is not None else np.empty((0, 3))
    rgb = out.rgb[rows] if out.rgb is not None else np.empty((0, 3), dtype=np.uint8)
    o = np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64).reshape(3)
    off = out.offsets[rows] if out.offsets is not None else np.empty((0, 3), dtype=np.float32)
    done, code, line, pos, count = _parse_point_lines(buf, n_lines, n_values, m, xyz,
                                                      out.intensity[rows], rgb, o, off, open_end)
    if code != OK:
        raise TextParseError(
            int(line), _point_message(buf, int(code), int(pos), int(count), n_values,
                                      n_lines, int(done)), int(code))
    return out, int(done), int(pos)


def _point_message(buf, code, pos, count, n_values, n_lines, done) -> str:
    if code == ERR_VALUE_COUNT:
        if count in (4, 7):
            return (f"line has {count} values, expected {n_values} "
                    "as on the scan's first point line")
        return f"line has {count} values, expected 4 or 7"
    if code == ERR_NOT_FINITE:
        what = "coordinate" if count < 3 else "intensity"
        return f"{what} is not finite ({_token(buf, pos)!r})"
    if code == ERR_COLOUR:
        return f"colour value {_token(buf, pos)!r} is outside 0..255"
    if code == ERR_LINE_COUNT:
        if done < n_lines:
            return f"expected {n_lines} point lines here, found {done}"
        return f"expected {n_lines} point lines here, found more text after them"
    return _token_message(buf, pos, code)
