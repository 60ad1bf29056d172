"""Numba kernels over byte buffers of PTX text: line scanning, point-line parsing, formatting.

Three families, each a kernel ``_foo`` with a typed wrapper ``foo`` beside it:

- line scanning for the index pass: :func:`find_byte`, :func:`skip_whitespace` and
  :func:`record_line_starts`, which walks a buffer counting newlines (vectorised over slices,
  see PERFORMANCE.md) and records the byte offset of every ``step``-th line start;
- parsing: :func:`parse_floats` (one header line) and :func:`parse_point_lines` (the point lines
  of one chunk: ``x y z intensity [r g b]``, transformed to world and missing returns marked);
- formatting for the writer: :func:`format_point_lines`, fixed-point decimals into a preallocated
  ``uint8`` buffer.

Numbers are parsed from bytes (sign, digits, ``.``, fraction, optional exponent) into an int64
mantissa of up to 18 significant digits and a decimal exponent. When the mantissa is below 2**53
and the exponent within +-22 (every token a PTX writer with <= 15 significant digits produces,
such as ``637012.240000``), one exact float operation gives the correctly rounded double
(Clinger's fast path). Otherwise the product mantissa x 10**exponent is formed in double-double
arithmetic from a table of 10**k split into two doubles, which is correctly rounded unless the
exact value lies within about 1e-30 (relative) of a rounding tie; digits past the 18th significant
one are dropped, and results in the subnormal range (below 2.2e-308) may be one unit in the last
place off. ``nan``, ``inf`` and ``infinity`` (any case, signed) parse to NaN/inf so that callers
can say "not finite" rather than "not a number".

Parse errors are reported as :class:`TextParseError` carrying the 0-based line index within the
buffer; the storage layer turns it into a file name and a 1-based line number.
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction

import numpy as np

from furnace_wall.tasks._jit import ngjit, ngjit_inline

__all__ = [
    "TextParseError",
    "PointFormatError",
    "ParsedPoints",
    "find_byte",
    "rfind_byte",
    "skip_whitespace",
    "record_line_starts",
    "parse_floats",
    "parse_point_lines",
    "parse_leading_point_lines",
    "empty_points",
    "format_point_lines",
    "format_line_bytes",
]

# error codes the kernels return (0 = fine)
OK = 0
ERR_NOT_A_NUMBER = 1
ERR_BINARY = 2
ERR_VALUE_COUNT = 3
ERR_NOT_FINITE = 4
ERR_COLOUR = 5
ERR_LINE_COUNT = 6
ERR_TOO_MANY = 7
# writer error codes
ERR_ROUNDS_TO_ZERO = 10
ERR_OUT_OF_RANGE = 11

_NL = 10
_CR = 13
_SP = 32
_TAB = 9

#: sub-block for newline counting: counted with a vectorised loop over a slice first
_SUB = 8192

# exact powers of ten for the fast path
_POW10 = np.array([10.0**k for k in range(23)], dtype=np.float64)
_INT_POW10 = np.array([10**k for k in range(19)], dtype=np.int64)

# double-double table of 10**e for e in [_DD_MIN, _DD_MAX], pre-scaled by 2**s (s = +-200 at the
# ends) so every entry and its Dekker split stay normal and finite; _DD_UNSCALE undoes it
_DD_MIN = -343
_DD_MAX = 308


def _dd_table() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = _DD_MAX - _DD_MIN + 1
    hi = np.empty(n)
    lo = np.empty(n)
    unscale = np.empty(n)
    for k in range(n):
        e = _DD_MIN + k
        s = 200 if e < -250 else (-200 if e > 250 else 0)
        exact = Fraction(10) ** e * Fraction(2) ** s
        h = float(exact)
        hi[k] = h
        lo[k] = float(exact - Fraction(h))
        unscale[k] = 2.0 ** (-s)
    return hi, lo, unscale


_DD_HI, _DD_LO, _DD_UNSCALE = _dd_table()
_TWO53 = 2**53
_MAX_DIGITS = 18


class TextParseError(ValueError):
    """Bad text in a buffer: ``line_index`` is the 0-based line within the buffer parsed."""

    def __init__(self, line_index: int, message: str, code: int = 0) -> None:
        self.line_index = int(line_index)
        self.message = message
        self.code = int(code)  #: one of the ``ERR_*`` codes (0 when not from a kernel)
        super().__init__(f"line index {line_index}: {message}")


class PointFormatError(ValueError):
    """A point the writer cannot format; ``point`` is its index in the arrays given."""

    def __init__(self, point: int, message: str) -> None:
        self.point = int(point)
        super().__init__(message)


# --------------------------------------------------------------------------- line scanning


_LO7 = np.uint64(0x7F7F7F7F7F7F7F7F)
_NL8 = np.uint64(0x0A0A0A0A0A0A0A0A)


@ngjit
def _count_newlines(v):  # pragma: no cover - compiled
    """How many LF bytes the slice ``v`` holds, eight bytes a step (SWAR, 2x the byte loop).

    For each 64-bit word x = w ^ 0x0A..0A, ``~(((x & 0x7F..) + 0x7F..) | x | 0x7F..)`` has the
    high bit of exactly the zero bytes set (no carries cross bytes); the bytes are then summed
    with shifts (no overflow, so the kernel also runs as plain Python).
    """
    nw = v.size // 8
    words = v[: nw * 8].view(np.uint64)
    total = np.uint64(0)
    for j in range(nw):
        x = words[j] ^ _NL8
        t = ~(((x & _LO7) + _LO7) | x | _LO7)
        b = t >> np.uint64(7)  # 1 in each byte that was LF
        b += b >> np.uint64(8)
        b += b >> np.uint64(16)
        b += b >> np.uint64(32)
        total += b & np.uint64(0xFF)
    n = np.int64(total)
    for j in range(nw * 8, v.size):
        if v[j] == _NL:
            n += 1
    return n


@ngjit
def _after_nth_newline(buf, pos, end, need):  # pragma: no cover - compiled
    """The byte after the ``need``-th LF (need >= 1) from ``buf[pos]``, and the LFs passed:
    (end, fewer than need) when ``buf[pos:end]`` holds fewer. Eight bytes a step as in
    :func:`_count_newlines`, then byte by byte within the word that holds it."""
    n = 0
    nw = (end - pos) // 8
    words = buf[pos: pos + nw * 8].view(np.uint64)
    for j in range(nw):
        x = words[j] ^ _NL8
        t = ~(((x & _LO7) + _LO7) | x | _LO7)
        b = t >> np.uint64(7)
        b += b >> np.uint64(8)
        b += b >> np.uint64(16)
        b += b >> np.uint64(32)
        c = np.int64(b & np.uint64(0xFF))
        if n + c >= need:
            i = pos + 8 * j
            while True:
                if buf[i] == _NL:
                    n += 1
                    if n == need:
                        return i + 1, n
                i += 1
        n += c
    i = pos + nw * 8
    while i < end:
        if buf[i] == _NL:
            n += 1
            if n == need:
                return i + 1, n
        i += 1
    return end, n


@ngjit
def _find_byte(buf, start, end, byte):  # pragma: no cover - compiled
    for i in range(start, end):
        if buf[i] == byte:
            return i
    return -1


@ngjit
def _rfind_byte(buf, start, end, byte):  # pragma: no cover - compiled
    for i in range(end - 1, start - 1, -1):
        if buf[i] == byte:
            return i
    return -1


def rfind_byte(buf: np.ndarray, start: int, end: int, byte: int) -> int:
    """Index of the last ``byte`` in ``buf[start:end]`` (absolute), or -1 when absent."""
    _check_buffer(buf)
    start, end = _clip(buf, start, end)
    return int(_rfind_byte(buf, start, end, np.uint8(byte)))


def find_byte(buf: np.ndarray, start: int, end: int, byte: int) -> int:
    """Index of the first ``byte`` in ``buf[start:end]`` (absolute), or -1 when absent."""
    _check_buffer(buf)
    start, end = _clip(buf, start, end)
    return int(_find_byte(buf, start, end, np.uint8(byte)))


@ngjit
def _skip_whitespace(buf, start, end):  # pragma: no cover - compiled
    newlines = 0
    i = start
    while i < end:
        c = buf[i]
        if c == _NL:
            newlines += 1
        elif c != _SP and c != _TAB and c != _CR:
            break
        i += 1
    return i, newlines


def skip_whitespace(buf: np.ndarray, start: int, end: int) -> tuple[int, int]:
    """Skip spaces, tabs, CR and LF from ``start``.

    Returns
    -------
    (pos, newlines)
        ``pos`` is the first non-whitespace byte (``end`` when there is none), ``newlines`` how
        many LF bytes were skipped.
    """
    _check_buffer(buf)
    start, end = _clip(buf, start, end)
    pos, nl = _skip_whitespace(buf, start, end)
    return int(pos), int(nl)


@ngjit
def _record_line_starts(buf, start, end, done, step, total, base, out, n_out):  # pragma: no cover
    """Count lines from ``buf[start]`` until ``total`` lines are done or ``end``; record starts.

    ``done`` lines are complete when ``buf[start]`` is reached. Whenever the count of complete
    lines reaches a multiple of ``step`` or ``total``, ``base + offset`` of the next byte is
    written to ``out[n_out]``. Returns (pos, done, n_out).
    """
    pos = start
    while pos < end and done < total:
        target = (done // step + 1) * step
        if target > total:
            target = total
        need = target - done
        if need > 64:
            # count whole sub-blocks with the vectorised loop, locate the line in the last one
            stop = pos + _SUB
            if stop > end:
                stop = end
            c = _count_newlines(buf[pos:stop])
            if c < need:
                done += c
                pos = stop
                continue
        # to the need-th newline (within one sub-block, or 64 lines), eight bytes a step (a
        # byte loop here was ~40 % of the index pass's kernel time)
        pos, c = _after_nth_newline(buf, pos, end, target - done)
        done += c
        if done == target:
            out[n_out] = base + pos
            n_out += 1
    return pos, done, n_out


def record_line_starts(
    buf: np.ndarray,
    start: int,
    end: int,
    done: int,
    step: int,
    total: int,
    base: int,
    out: np.ndarray,
    n_out: int,
) -> tuple[int, int, int]:
    """Walk lines of ``buf[start:end]`` and record the byte offset of every ``step``-th line start.

    Parameters
    ----------
    buf : uint8 array
        The bytes (one block of a file).
    start, end : int
        The range of ``buf`` to walk.
    done : int
        Lines already complete before ``buf[start]``.
    step : int
        Record after every ``step`` complete lines (and after ``total``).
    total : int
        Stop once this many lines are complete.
    base : int
        File offset of ``buf[0]``: recorded values are ``base + index``.
    out : int64 array
        Where offsets go, from ``out[n_out]`` on; must have room for every record.
    n_out : int
        Entries of ``out`` already filled.

    Returns
    -------
    (pos, done, n_out)
        Where the walk stopped (just past the last complete line when ``total`` is reached,
        ``end`` otherwise), the lines complete and the entries of ``out`` filled.
    """
    _check_buffer(buf)
    start, end = _clip(buf, start, end)
    if step < 1 or total < 0 or done < 0:
        raise ValueError(f"bad line walk: step={step}, total={total}, done={done}")
    if out.dtype != np.int64 or out.ndim != 1:
        raise ValueError("out must be a 1-D int64 array")
    room = out.size - n_out
    wanted = 0
    if total > done:
        wanted = total // step - done // step + (1 if total % step else 0)
    if room < wanted:
        raise ValueError(f"out has room for {room} offsets, the walk may need {wanted}")
    pos, d, n = _record_line_starts(buf, start, end, done, step, total, base, out, n_out)
    return int(pos), int(d), int(n)


# --------------------------------------------------------------------------- numbers


@ngjit
def _two_prod(a, b):  # pragma: no cover - compiled
    """a * b as p + e exactly (Dekker, no FMA needed)."""
    p = a * b
    t = 134217729.0 * a
    ah = t - (t - a)
    al = a - ah
    t = 134217729.0 * b
    bh = t - (t - b)
    bl = b - bh
    e = ((ah * bh - p) + ah * bl + al * bh) + al * bl
    return p, e


@ngjit
def _scale10(m, e):  # pragma: no cover - compiled
    """The double nearest m * 10**e for an int64 mantissa 0 < m < 10**18."""
    if m <= _TWO53:
        if 0 <= e <= 22:
            return np.float64(m) * _POW10[e]
        if -22 <= e < 0:
            return np.float64(m) / _POW10[-e]
    if e > _DD_MAX:
        return np.inf
    if e < _DD_MIN:
        return 0.0
    k = e - _DD_MIN
    ph = _DD_HI[k]
    pl = _DD_LO[k]
    mh = np.float64(m)
    ml = np.float64(m - np.int64(mh))
    p, err = _two_prod(mh, ph)
    t = err + (mh * pl + ml * ph)
    return (p + t) * _DD_UNSCALE[k]


@ngjit
def _is_space(c):  # pragma: no cover - compiled
    return c == _SP or c == _TAB or c == _CR or c == _NL


@ngjit
def _lower(c):  # pragma: no cover - compiled
    if 65 <= c <= 90:
        return c + 32
    return c


@ngjit
def _match_word(buf, i, n, word):  # pragma: no cover - compiled
    """Whether buf[i:] starts with ``word`` (lower-case ASCII codes), case-insensitively."""
    if i + word.size > n:
        return False
    for j in range(word.size):
        if _lower(np.int64(buf[i + j])) != word[j]:
            return False
    return True


_NAN_WORD = np.frombuffer(b"nan", dtype=np.uint8).astype(np.int64)
_INF_WORD = np.frombuffer(b"inf", dtype=np.uint8).astype(np.int64)
_INFINITY_WORD = np.frombuffer(b"infinity", dtype=np.uint8).astype(np.int64)


@ngjit
def _parse_number(buf, i, n):  # pragma: no cover - compiled
    """Parse the token at ``buf[i]`` (not whitespace). Returns (value, end, code).

    On success ``end`` is the byte after the token (whitespace or ``n``). On failure ``code`` is
    ERR_NOT_A_NUMBER or ERR_BINARY and ``end`` is where parsing stopped.
    """
    neg = False
    c = np.int64(buf[i])
    if c == 45:
        neg = True
        i += 1
    elif c == 43:
        i += 1
    m = np.int64(0)
    e = 0
    nd = 0
    digits = False
    while i < n:
        d = np.int64(buf[i]) - 48
        if d < 0 or d > 9:
            break
        digits = True
        if m != 0 or d != 0:
            if nd < _MAX_DIGITS:
                m = m * 10 + d
                nd += 1
            else:
                e += 1
        i += 1
    if i < n and buf[i] == 46:
        i += 1
        while i < n:
            d = np.int64(buf[i]) - 48
            if d < 0 or d > 9:
                break
            digits = True
            if m == 0 and d == 0:
                e -= 1
            elif nd < _MAX_DIGITS:
                m = m * 10 + d
                nd += 1
                e -= 1
            i += 1
    if not digits:
        # nan / inf / infinity
        v = np.nan
        if _match_word(buf, i, n, _INFINITY_WORD):
            i += 8
            v = np.inf
        elif _match_word(buf, i, n, _INF_WORD):
            i += 3
            v = np.inf
        elif _match_word(buf, i, n, _NAN_WORD):
            i += 3
        else:
            return 0.0, i, _bad_token_code(buf, i, n)
        if i < n and not _is_space(buf[i]):
            return 0.0, i, _bad_token_code(buf, i, n)
        return (-v if neg else v), i, OK
    if i < n and (buf[i] == 101 or buf[i] == 69):
        i += 1
        eneg = False
        if i < n and (buf[i] == 45 or buf[i] == 43):
            eneg = buf[i] == 45
            i += 1
        x = 0
        edigits = False
        while i < n:
            d = np.int64(buf[i]) - 48
            if d < 0 or d > 9:
                break
            edigits = True
            if x < 100000:
                x = x * 10 + d
            i += 1
        if not edigits:
            return 0.0, i, _bad_token_code(buf, i, n)
        e += -x if eneg else x
    if i < n and not _is_space(buf[i]):
        return 0.0, i, _bad_token_code(buf, i, n)
    if m == 0:
        v = 0.0
    else:
        v = _scale10(m, e)
    return (-v if neg else v), i, OK


@ngjit
def _parse_token(buf, i, n):  # pragma: no cover - compiled
    """Parse the token at ``buf[i]``: a fast path for plain decimals, else :func:`_parse_number`.

    The fast path takes ``[-+]digits[.digits]`` with at most 18 digits in all (leading zeros
    included) ended by whitespace or the buffer's end, so no digit is dropped and no exponent
    is read; anything else is parsed again from the start by the general routine.
    """
    tok = i
    neg = False
    c = buf[i]
    if c == 45:
        neg = True
        i += 1
    elif c == 43:
        i += 1
    m = np.int64(0)
    s0 = i
    # at most 18 digits are taken (no int64 overflow); a 19th is not whitespace, so it sends
    # the token to the general routine below
    stop = min(n, i + _MAX_DIGITS)
    while i < stop:
        c = buf[i]
        if c < 48 or c > 57:
            break
        m = m * 10 + (np.int64(c) - 48)
        i += 1
    nd = i - s0
    e = 0
    if i < n and buf[i] == 46:
        i += 1
        s1 = i
        stop = min(n, i + _MAX_DIGITS - nd)
        while i < stop:
            c = buf[i]
            if c < 48 or c > 57:
                break
            m = m * 10 + (np.int64(c) - 48)
            i += 1
        e = s1 - i
        nd -= e
    if nd == 0 or (i < n and not _is_space(buf[i])):
        return _parse_number(buf, tok, n)
    if m <= _TWO53 and e >= -22:
        v = np.float64(m) / _POW10[-e]  # exact operands: the correctly rounded quotient
    else:
        v = _scale10(m, e)
    return (-v if neg else v), i, OK


@ngjit
def _bad_token_code(buf, i, n):  # pragma: no cover - compiled
    """ERR_BINARY when the rest of the token (from i) has a control byte, else ERR_NOT_A_NUMBER."""
    while i < n and not _is_space(buf[i]):
        if _is_control(buf[i]):
            return ERR_BINARY
        i += 1
    return ERR_NOT_A_NUMBER


@ngjit
def _is_control(c):  # pragma: no cover - compiled
    return (c < 32 and c != _TAB and c != _NL and c != _CR) or c == 127


@ngjit
def _parse_floats(buf, out):  # pragma: no cover - compiled
    """Parse whitespace-separated numbers of ``buf`` into ``out``. Returns (count, code, pos)."""
    n = buf.size
    i = 0
    k = 0
    while True:
        while i < n and _is_space(buf[i]):
            i += 1
        if i >= n:
            return k, OK, i
        if _is_control(buf[i]):
            return k, ERR_BINARY, i
        tok = i
        v, i, code = _parse_token(buf, i, n)
        if code != OK:
            return k, code, tok
        if k >= out.size:
            return k + 1, ERR_TOO_MANY, tok
        out[k] = v
        k += 1


def parse_floats(text: bytes | np.ndarray, max_count: int = 64) -> np.ndarray:
    """Parse whitespace-separated numbers (one header line, or test tokens) to float64.

    Parameters
    ----------
    text : bytes or uint8 array
        The text; spaces, tabs, CR and LF separate tokens.
    max_count : int
        Most numbers accepted.

    Returns
    -------
    float64 array
        The values in order; ``nan``/``inf`` tokens and overflowing ones (``1e999``) come out
        non-finite, for the caller to reject.

    Raises
    ------
    TextParseError
        A token that is not a number, a control byte, or more than ``max_count`` numbers
        (``line_index`` is 0; ``message`` quotes the token).
    """
    buf = _as_buffer(text)
    out = np.empty(max_count, dtype=np.float64)
    k, code, pos = _parse_floats(buf, out)
    if code != OK:
        if code == ERR_TOO_MANY:
            raise TextParseError(0, f"more than {max_count} numbers")
        raise TextParseError(0, _token_message(buf, int(pos), int(code)), int(code))
    return out[:k].copy()


# --------------------------------------------------------------------------- point lines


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


def _token(buf: np.ndarray, pos: int, limit: int = 40) -> str:
    """The token at ``pos`` (up to whitespace), decoded for a message."""
    end = pos
    n = buf.size
    while end < n and end - pos < limit and buf[end] not in (_SP, _TAB, _CR, _NL):
        end += 1
    return bytes(buf[pos:end]).decode("latin-1")


def _token_message(buf: np.ndarray, pos: int, code: int) -> str:
    if code == ERR_BINARY:
        j = pos
        while j < buf.size and not _is_control_py(int(buf[j])):
            j += 1
        byte = int(buf[j]) if j < buf.size else 0
        return f"binary data (byte 0x{byte:02x}): this is not PTX text"
    return f"{_token(buf, pos)!r} is not a number"


def _is_control_py(c: int) -> bool:
    return (c < 32 and c not in (_TAB, _NL, _CR)) or c == 127


# --------------------------------------------------------------------------- formatting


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


# --------------------------------------------------------------------------- helpers


def _as_buffer(text: bytes | np.ndarray) -> np.ndarray:
    if isinstance(text, np.ndarray):
        _check_buffer(text)
        return text
    # writable, like every other buffer here, so the kernels compile once (numba specialises
    # on read-only arrays)
    return np.frombuffer(bytearray(text), dtype=np.uint8)


def _check_buffer(buf: np.ndarray) -> None:
    if not isinstance(buf, np.ndarray) or buf.dtype != np.uint8 or buf.ndim != 1:
        raise ValueError("expected a 1-D uint8 array of bytes")


def _clip(buf: np.ndarray, start: int, end: int) -> tuple[int, int]:
    if not 0 <= start <= end <= buf.size:
        raise ValueError(f"range [{start}, {end}) is outside the buffer of {buf.size} bytes")
    return int(start), int(end)
