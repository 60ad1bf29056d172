"""Decimal numbers parsed from bytes: the token kernels every parser calls, and
:func:`parse_floats` for one header line.

A token (sign, digits, ``.``, fraction, optional exponent) becomes an int64 mantissa of up to 18
significant digits and a decimal exponent, turned into the correctly rounded double by Clinger's
fast path or double-double arithmetic (see :mod:`furnace_wall.tasks.textparse`).
"""

from __future__ import annotations

from fractions import Fraction

import numpy as np

from furnace_wall.tasks._jit import ngjit
from furnace_wall.tasks.textparse.codes import (
    _CR,
    _NL,
    _SP,
    _TAB,
    ERR_BINARY,
    ERR_NOT_A_NUMBER,
    ERR_TOO_MANY,
    OK,
    TextParseError,
    _as_buffer,
    _token_message,
)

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
