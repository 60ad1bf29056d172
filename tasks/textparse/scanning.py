"""Line scanning for the index pass: bytes found forwards and backwards, whitespace skipped, and
the byte offset of every ``step``-th line start recorded while newlines are counted (a
vectorised count over slices of the buffer).
"""

from __future__ import annotations

import numpy as np

from furnace_wall.tasks._jit import ngjit
from furnace_wall.tasks.textparse.codes import _CR, _NL, _SP, _TAB, _check_buffer, _clip

#: sub-block for newline counting: counted with a vectorised loop over a slice first
_SUB = 8192


_LO7 = np.uint64(0x7F7F7F7F7F7F7F7F)
_NL8 = np.uint64(0x0A0A0A0A0A0A0A0A)


@ngjit
def _count_newlines(v):  # pragma: no cover - compiled
    """How many LF bytes the slice ``v`` holds, eight bytes a step (SWAR, faster than a byte
    loop: the index pass in ``benchmarks/bench_ingest.py``).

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
        # byte loop here was a large part of the index pass's kernel time)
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
