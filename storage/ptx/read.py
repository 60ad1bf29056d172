"""Reading a scan's points: chunks at the byte offsets the index found (:func:`read_chunk`,
:func:`read_columns`, :func:`read_scan`), or without an index, on from where the chunk
before ended (:func:`read_columns_from`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np

from furnace_wall.storage.errors import PTXFormatError
from furnace_wall.storage.localread import aligned_buffer
from furnace_wall.storage.ptx.cursor import _ranges
from furnace_wall.storage.ptx.header import ScanChunk, ScanHeader, _truncated
from furnace_wall.tasks.textparse import (
    ParsedPoints,
    TextParseError,
    empty_points,
    parse_leading_point_lines,
    parse_point_lines,
    rfind_byte,
    skip_whitespace,
)
from furnace_wall.tasks.textparse.codes import ERR_LINE_COUNT


def read_chunk(header: ScanHeader, chunk: int) -> ScanChunk:
    """Read and parse one column chunk of a scan to world coordinates.

    Seeks to the chunk's first byte and reads exactly to the next chunk's, so memory is
    proportional to the chunk.

    Parameters
    ----------
    header : ScanHeader
        From :func:`index_ptx`.
    chunk : int
        0-based chunk of the scan.

    Returns
    -------
    ScanChunk
        Columns ``header.chunk_columns_range(chunk)``.

    Raises
    ------
    PTXFormatError
        A token that is not a number, control bytes, a line with the wrong number of values,
        a coordinate or intensity that is not finite, a colour outside 0..255, or a file that
        changed since it was indexed; with the absolute 1-based line number.
    IndexError
        ``chunk`` outside the scan.
    """
    header.chunk_columns_range(chunk)  # validates chunk
    with _ranges(header.path) as ranges:
        return _read_chunks(ranges, header, chunk, chunk + 1)


def read_columns(header: ScanHeader, c0: int, c1: int, start_byte: int,
                 stop_byte: int, origin: Sequence[float] | None = None, *,
                 column_offsets: Sequence[int] | None = None, world: bool = True) -> ScanChunk:
    """Read and parse columns ``[c0, c1)`` of a scan, given their byte range.

    For a read that does not follow the header's chunks (a chunk with halo columns of its
    neighbours, say): ``start_byte`` and ``stop_byte`` are the offsets of columns ``c0`` and
    ``c1`` from an index of one column per chunk (``index_ptx(path, 1)``). With
    ``column_offsets`` (that index's offsets of columns ``c0`` to ``c1``, both included), the
    columns are parsed in pieces of about :data:`PARSE_PIECE_BYTES` while the bytes after them
    are read.

    Raises
    ------
    PTXFormatError
        As :func:`read_chunk`.
    ValueError
        An empty or out-of-range column range, or column offsets that do not fit it.

    With ``origin``, the points also come as float32 offsets from it (``ScanChunk.offsets``,
    as the store keeps them) and ``xyz`` is what those offsets make again; without ``world``
    (with ``origin`` only), as the offsets alone (``xyz`` None: less parse time, as the
    ingest's throughput in ``benchmarks/bench_ingest.py`` shows).
    """
    if not 0 <= c0 < c1 <= header.columns:
        raise ValueError(f"columns [{c0}, {c1}) are not inside the {header.columns} columns of "
                         f"{header.path}")
    if column_offsets is None:
        offsets: tuple[int, ...] = (int(start_byte), int(stop_byte))
    else:
        offsets = tuple(int(o) for o in column_offsets)
        if len(offsets) != c1 - c0 + 1 or offsets[0] != start_byte or offsets[-1] != stop_byte \
                or any(b < a for a, b in zip(offsets, offsets[1:], strict=False)):
            raise ValueError(f"{len(offsets)} column offsets do not fit columns [{c0}, {c1}) "
                             f"at bytes [{start_byte}, {stop_byte}) of {header.path}")
    # the same scan seen as exactly these columns: one chunk, or one chunk a column
    per = c1 - c0 if column_offsets is None else 1
    window = dataclasses.replace(header, columns=c1 - c0, chunk_columns=per,
                                 data_line=header.data_line + c0 * header.rows,
                                 chunk_offsets=offsets)
    with _ranges(header.path) as ranges:
        out = _read_chunks(ranges, window, 0, window.n_chunks, origin, world)
    return ScanChunk(out.xyz, out.intensity, out.rgb, (c0, c1), out.offsets)


def read_scan(header: ScanHeader) -> ScanChunk:
    """Read every column of a (small) scan at once; see :func:`read_chunk`."""
    with _ranges(header.path) as ranges:
        return _read_chunks(ranges, header, 0, header.n_chunks)


#: bytes of whole chunks parsed at once while the bytes after them are read
PARSE_PIECE_BYTES = 4 << 20
#: a point line past the first longer than this is not PTX (:func:`read_columns_from`, which
#: has no index to say where the line ends, reads on until it finds the LF)
LONGEST_POINT_LINE = 64 << 20
#: bytes of the first piece of a read on (:func:`read_columns_from`): the parse waits for
#: them (``furnace_wall.storage.localread.FIRST_BLOCK``)
FIRST_PIECE_BYTES = 1 << 20


def _pieces(header: ScanHeader, c_from: int, c_to: int) -> list[tuple[int, int]]:
    """Chunks ``[c_from, c_to)`` in runs ``(first, end)`` of about :data:`PARSE_PIECE_BYTES`."""
    offsets = header.chunk_offsets
    runs, first = [], c_from
    for c in range(c_from + 1, c_to + 1):
        if c == c_to or offsets[c] - offsets[first] >= PARSE_PIECE_BYTES:
            runs.append((first, c))
            first = c
    return runs


def _read_chunks(ranges: Any, header: ScanHeader, c_from: int, c_to: int,
                 origin: Sequence[float] | None = None, world: bool = True) -> ScanChunk:
    """Chunks ``[c_from, c_to)``, read in a thread while the chunks that have come are parsed
    (in runs of :func:`_pieces`)."""
    start = header.chunk_offsets[c_from]
    stop = header.chunk_offsets[c_to]
    c0 = header.chunk_columns_range(c_from)[0]
    c1 = header.chunk_columns_range(c_to - 1)[1]
    first_line = header.chunk_first_line(c_from)
    n_lines = (c1 - c0) * header.rows
    o = None if origin is None else np.asarray(origin, np.float64)
    m = header.matrix_array()
    buf = aligned_buffer(stop - start, start)
    pending = ranges.start(buf, start)
    try:
        parsed = empty_points(n_lines, header.n_values, o is not None, world=world)
        for a, b in _pieces(header, c_from, c_to):
            lo, hi = header.chunk_offsets[a] - start, header.chunk_offsets[b] - start
            n = pending.wait(hi)
            if n < hi:
                raise PTXFormatError(header.path, first_line,
                                     f"file ends {buf.size - n} bytes early: it changed since "
                                     "it was indexed")
            row = (header.chunk_columns_range(a)[0] - c0) * header.rows
            rows = (header.chunk_columns_range(b - 1)[1] - c0) * header.rows - row
            try:
                parse_point_lines(buf[lo:hi], rows, header.n_values, m, o, into=(parsed, row))
            except TextParseError as e:
                message = e.message
                if e.code == ERR_LINE_COUNT:
                    message += ": the file changed since it was indexed"
                raise PTXFormatError(header.path, first_line + row + e.line_index,
                                     message) from None
    finally:
        pending.stop()
    return _as_columns(parsed, c0, c1, header.rows)


def _as_columns(parsed: ParsedPoints, c0: int, c1: int, rows: int) -> ScanChunk:
    """Parsed lines of columns ``[c0, c1)`` shaped as those columns."""
    shape = (c1 - c0, rows)
    return ScanChunk(
        xyz=None if parsed.xyz is None else parsed.xyz.reshape(*shape, 3),
        intensity=parsed.intensity.reshape(shape),
        rgb=None if parsed.rgb is None else parsed.rgb.reshape(*shape, 3),
        columns=(c0, c1),
        offsets=None if parsed.offsets is None else parsed.offsets.reshape(*shape, 3),
    )


class TextAfterScan(Exception):
    """More than whitespace follows a scan read to its end with :func:`read_columns_from`:
    another scan, or text that is not one (which :func:`index_ptx` reports). ``read`` is what
    the read gave all the same (its columns are whole), in the process that raised it."""

    def __init__(self, path: str, offset: int,
                 read: tuple[ScanChunk, dict[int, int]] | None = None) -> None:
        self.path = path
        self.offset = int(offset)
        self.read = read
        super().__init__(f"{path}: text after the first scan at byte {offset}")

    def __reduce__(self) -> tuple[Any, ...]:
        return (TextAfterScan, (self.path, self.offset))


def read_columns_from(header: ScanHeader, c0: int, c1: int, start_byte: int,
                      origin: Sequence[float] | None = None, *, marks: Sequence[int] = (),
                      size_hint: int | None = None, to_end: bool = False,
                      world: bool = True) -> tuple[ScanChunk, dict[int, int]]:
    """Read and parse columns ``[c0, c1)`` of a scan from ``start_byte`` (where column ``c0``
    starts), finding where they end as they are parsed: no index needed.

    The bytes are read in a thread, ``size_hint`` of them at first (a guess: a short one is
    read on from where the lines parsed end), while the lines that have come are parsed in
    pieces of about :data:`PARSE_PIECE_BYTES`.

    Parameters
    ----------
    marks : sequence of int
        Columns in ``[c0, c1]`` whose first byte to report (``c1``: the byte after the last
        column read, always reported).
    to_end : bool
        Columns up to the scan's last (``c1 == header.columns``): check that only whitespace
        follows them to the end of the file.
    world : bool
        As :func:`read_columns`'s.

    Returns
    -------
    (ScanChunk, dict)
        The columns, as :func:`read_columns` gives them, and the file offset of each mark.

    Raises
    ------
    PTXFormatError
        As :func:`read_chunk`, and a truncated scan as :func:`index_ptx` reports it.
    TextAfterScan
        With ``to_end``, more than whitespace after the scan.
    """
    if not 0 <= c0 < c1 <= header.columns:
        raise ValueError(f"columns [{c0}, {c1}) are not inside the {header.columns} columns of "
                         f"{header.path}")
    if to_end and c1 != header.columns:
        raise ValueError(f"columns [{c0}, {c1}) do not end the scan of {header.columns} columns")
    wanted = sorted({int(c) for c in marks} | {c1})
    if wanted[0] < c0 or wanted[-1] != c1:
        raise ValueError(f"marks {list(marks)} are not inside columns [{c0}, {c1}]")
    rows = header.rows
    n_lines = (c1 - c0) * rows
    targets = [(c - c0) * rows for c in wanted]
    first_line = header.data_line + c0 * rows
    o = None if origin is None else np.asarray(origin, np.float64)
    m = header.matrix_array()
    parsed = empty_points(n_lines, header.n_values, o is not None, world=world)
    found: dict[int, int] = {}
    size = int(size_hint) if size_hint else n_lines * 64
    with _ranges(header.path) as ranges:
        base, pos, done, t = int(start_byte), 0, 0, 0
        counted = False  # the lines left at the end of the file
        buf = aligned_buffer(max(size, 1), base)
        pending = ranges.start(buf, base)
        try:
            want = min(FIRST_PIECE_BYTES, buf.size)
            while True:
                while t < len(targets) and done == targets[t]:
                    found[wanted[t]] = base + pos
                    t += 1
                if done == n_lines:
                    break
                got = pending.wait(want)
                eof = got < want  # the read ended before the bytes asked for
                if eof and not counted:
                    # the lines left to the end of the file, counted as the index counts them
                    # (a last line without LF too): too few is a truncated scan, reported as
                    # the index reports it, whatever a cut last line would parse to
                    counted = True
                    left = done + int(np.count_nonzero(buf[pos:got] == 10))
                    left += 1 if got > pos and buf[got - 1] != 10 else 0
                    if c0 * rows + left < header.n_points:
                        raise _truncated(header.path, f"scan {header.index + 1}",
                                         header.data_line, header.n_points, c0 * rows + left)
                last = rfind_byte(buf, pos, got, 10)
                if last >= 0:
                    piece = buf[pos:last + 1]
                elif eof and got > pos:
                    # the file's last line, without an LF: parsed as one that has it
                    piece = np.concatenate([buf[pos:got], np.array([10], np.uint8)])
                elif eof:  # pragma: no cover - the count above saw it
                    raise _truncated(header.path, f"scan {header.index + 1}",
                                     header.data_line, header.n_points, c0 * rows + done)
                elif got - pos > LONGEST_POINT_LINE:
                    raise PTXFormatError(header.path, first_line + done,
                                         f"point line is longer than {LONGEST_POINT_LINE} bytes")
                elif got < buf.size:
                    want = min(got + PARSE_PIECE_BYTES, buf.size)  # the line's end is coming
                    continue
                else:
                    # the guess was short, or the buffer ends inside a long line: read on from
                    # the line's start into a larger buffer
                    pending.stop()
                    per = (base + pos - start_byte) / done if done else 64.0
                    size = max(int((n_lines - done) * per * 1.05), 2 * (got - pos)) + (64 << 10)
                    base += pos
                    pos = 0
                    buf = aligned_buffer(size, base)
                    pending = ranges.start(buf, base)
                    want = min(PARSE_PIECE_BYTES, buf.size)
                    continue
                try:
                    k, nbytes = parse_leading_point_lines(piece, targets[t] - done,
                                                          header.n_values, m, o,
                                                          into=(parsed, done))
                except TextParseError as e:
                    raise PTXFormatError(header.path, first_line + done + e.line_index,
                                         e.message) from None
                done += k
                pos += min(nbytes, got - pos)
                want = min(pos + PARSE_PIECE_BYTES, buf.size)
            after = None
            if to_end:
                after, pending = _text_after(ranges, buf, base, pos, pending)
        finally:
            pending.stop()
    read = (_as_columns(parsed, c0, c1, rows), found)
    if after is not None:
        raise TextAfterScan(header.path, after, read)
    return read


def _text_after(ranges: Any, buf: np.ndarray, base: int, pos: int,
                pending: Any) -> tuple[int | None, Any]:
    """The byte of the first text other than whitespace from ``base + pos`` to the end of the
    file (None: none), and the read in progress (for the caller to stop)."""
    while True:
        got = pending.wait(buf.size)
        p, _ = skip_whitespace(buf, pos, got)
        if p < got:
            return base + p, pending
        if got < buf.size:
            return None, pending
        pending.stop()
        base += got
        pos = 0
        buf = aligned_buffer(64 << 10, base)
        pending = ranges.start(buf, base)
