"""PTX files: index (byte offsets of column chunks), read chunks to world points, write scans.

A PTX file holds one or more scans, each a 10-line header (columns, rows, scanner position,
three scanner axes, the 4 x 4 registration matrix one row a line) and ``columns * rows`` point
lines, column after column: line ``i`` of a scan is column ``i // rows``, row ``i % rows``. A
point line is ``x y z intensity`` or ``x y z intensity r g b`` in the scanner frame; world is the
row vector ``[x y z 1] . M`` in float64. ``0 0 0 ...`` is a missing return: it keeps its grid
cell with NaN coordinates and intensity.

:func:`index_ptx` makes one pass over the bytes in blocks read into two reused buffers (memory
does not grow with the file), parses and checks every header and records where each chunk of
``chunk_columns`` columns starts, so :func:`read_chunk` can later seek and parse exactly one
chunk (memory proportional to the chunk). :func:`write_ptx` formats with a numba kernel into a
reused buffer and renames a temporary file into place.

Bad input raises :class:`~furnace_wall.storage.errors.PTXFormatError` with the file, the 1-based line and what
is wrong: header and truncation problems from :func:`index_ptx`, bad tokens from
:func:`read_chunk`. Scans are counted from 1 in messages ("scan 1 is truncated"), from 0 in
:attr:`ScanHeader.index`. Leniencies, on purpose: blank lines before a header and whitespace at
the end of the file are skipped; a UTF-8 byte-order mark at the start is ignored; CR is
whitespace anywhere; colours may be written as decimals (rounded). Files are opened with
fsspec, so URLs (``s3://...``) work where fsspec has the backend.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import re
import uuid
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import fsspec
import numpy as np
from fsspec.implementations.local import LocalFileSystem

from furnace_wall.storage.errors import PTXFormatError
from furnace_wall.storage.localread import RangeReader, aligned_buffer, readinto_at
from furnace_wall.tasks.textparse import (
    ParsedPoints,
    PointFormatError,
    TextParseError,
    empty_points,
    find_byte,
    format_point_lines,
    parse_floats,
    parse_leading_point_lines,
    parse_point_lines,
    record_line_starts,
    rfind_byte,
    skip_whitespace,
)
from furnace_wall.tasks.textparse.codes import ERR_LINE_COUNT

__all__ = [
    "FileProbe",
    "PTXScan",
    "ScanChunk",
    "ScanHeader",
    "TextAfterScan",
    "TruncatedScan",
    "index_ptx",
    "probe_ptx",
    "read_chunk",
    "read_columns_from",
    "read_scan",
    "write_ptx",
]

HEADER_LINES = 10
#: longest header or first point line accepted, bytes (a longer one is not PTX)
MAX_LINE_BYTES = 1 << 16
#: bytes the writer formats before each write
WRITE_BUFFER_BYTES = 8 << 20

_INT_RE = re.compile(rb"\+?[0-9]+")
_UTF8_BOM = b"\xef\xbb\xbf"


# --------------------------------------------------------------------------- records


@dataclass(frozen=True, slots=True)
class ScanHeader:
    """One scan of a PTX file: its header and where its column chunks start (bytes)."""

    path: str
    index: int
    columns: int
    rows: int
    scanner_position: tuple[float, float, float]
    scanner_axes: tuple[tuple[float, float, float], ...]
    matrix: tuple[float, ...]
    header_line: int
    data_line: int
    n_values: int
    chunk_columns: int
    chunk_offsets: tuple[int, ...]

    def matrix_array(self) -> np.ndarray:
        """The registration matrix M, (4, 4) float64: world = [x y z 1] . M."""
        return np.array(self.matrix, dtype=np.float64).reshape(4, 4)

    @property
    def n_chunks(self) -> int:
        """Number of column chunks (the last may be narrower)."""
        return len(self.chunk_offsets) - 1

    @property
    def n_points(self) -> int:
        """Grid cells of the scan (missing returns included)."""
        return self.columns * self.rows

    def chunk_columns_range(self, chunk: int) -> tuple[int, int]:
        """Columns ``[c0, c1)`` of ``chunk``."""
        self._check_chunk(chunk)
        c0 = chunk * self.chunk_columns
        return c0, min(c0 + self.chunk_columns, self.columns)

    def chunk_first_line(self, chunk: int) -> int:
        """1-based line number of the first point line of ``chunk``."""
        self._check_chunk(chunk)
        return self.data_line + chunk * self.chunk_columns * self.rows

    def _check_chunk(self, chunk: int) -> None:
        if not 0 <= chunk < self.n_chunks:
            raise IndexError(f"chunk {chunk} is outside 0..{self.n_chunks - 1} of {self.path}")


@dataclass(frozen=True, slots=True, eq=False)
class ScanChunk:
    """Whole columns ``[c0, c1)`` of one scan in world coordinates."""

    #: (ncols, rows, 3) float64 world metres, NaN where missing (None: read as offsets alone)
    xyz: np.ndarray | None
    intensity: np.ndarray  #: (ncols, rows) float32, NaN where missing
    rgb: np.ndarray | None  #: (ncols, rows, 3) uint8 when the scan has 7 values a line
    columns: tuple[int, int]
    #: (ncols, rows, 3) float32 metres from the origin the read was given (and xyz then what
    #: they make again), else None
    offsets: np.ndarray | None = None


@dataclass(frozen=True, slots=True, eq=False)
class PTXScan:
    """One scan to write, in its scanner frame (what :func:`write_ptx` takes)."""

    xyz: np.ndarray  #: (columns, rows, 3) float metres, scanner frame; NaN = missing return
    intensity: np.ndarray  #: (columns, rows) float
    matrix: np.ndarray  #: (4, 4) float64, world = [x y z 1] . M
    scanner_position: tuple[float, float, float]
    scanner_axes: np.ndarray  #: (3, 3), one axis a row
    rgb: np.ndarray | None = None  #: (columns, rows, 3) uint8


# --------------------------------------------------------------------------- index


class _Done:
    """A read that is complete (fsspec's files are read at once)."""

    def __init__(self, got: int) -> None:
        self.got = got

    def wait(self, n: int) -> int:
        return self.got

    def stop(self) -> None:
        pass


class _FsspecRanges:
    def __init__(self, f: Any) -> None:
        self._f = f

    def start(self, out: np.ndarray, offset: int) -> _Done:
        mv = memoryview(out).cast("B") if out.size else memoryview(b"")
        return _Done(readinto_at(self._f, mv, offset))


@contextlib.contextmanager
def _ranges(path: str) -> Iterator[Any]:
    """Range reads of ``path``, ``start(out, offset)`` -> a read to ``wait(n)`` for: a
    :class:`~furnace_wall.storage.localread.RangeReader` for a local file (the page cache where it holds the
    bytes, the disk directly past it, in a thread beside the parse), else the fsspec file."""
    fs, local_path = fsspec.core.url_to_fs(path)
    if isinstance(fs, LocalFileSystem):
        with RangeReader(local_path) as reader:
            yield reader
        return
    with fs.open(local_path, "rb") as f:
        yield _FsspecRanges(f)


class _Cursor:
    """Reads a file forward in blocks, the next one while this one is used, counting lines."""

    def __init__(self, ranges: Any, block_bytes: int) -> None:
        self._ranges = ranges
        # two buffers: the next block is read into one while the other is indexed; placed for
        # direct reads (blocks of a multiple of 4 KiB start at aligned offsets)
        self._bufs = (aligned_buffer(block_bytes, 0), aligned_buffer(block_bytes, 0))
        self._next: tuple[Any, int] | None = None  # the read of the next block, its buffer
        self.buf = self._bufs[0]
        self.base = 0  # file offset of buf[0]
        self.pos = 0
        self.end = 0
        self.eof = False
        self.line = 1  # 1-based number of the line the cursor is in
        self.last_byte = -1  # the byte before the cursor (-1 at the start of the file)

    @property
    def offset(self) -> int:
        return self.base + self.pos

    def refill(self) -> bool:
        """Read the next block once the current one is used up; False at end of file."""
        if self.pos < self.end:
            return True
        if self.eof:
            return False
        self.base += self.end
        self.pos = self.end = 0
        size = self.buf.size
        if self._next is None:  # the first block
            self._next = (self._ranges.start(self._bufs[0], self.base), 0)
        pending, which = self._next
        n = pending.wait(size)
        self.buf = self._bufs[which]
        self.eof = n < size
        self.end = n
        self._next = None if self.eof else \
            (self._ranges.start(self._bufs[1 - which], self.base + size), 1 - which)
        return n > 0

    def consumed_to(self, pos: int) -> None:
        if pos > self.pos:
            self.last_byte = int(self.buf[pos - 1])
        self.pos = pos

    def readline(self) -> tuple[bytes, bool] | None:
        """The next line without its LF (None at end of file) and whether it was cut short."""
        pieces: list[bytes] = []
        total = 0
        while True:
            if not self.refill():
                if pieces:
                    self.line += 1
                    return b"".join(pieces), False
                return None
            limit = min(self.end, self.pos + MAX_LINE_BYTES + 1 - total)
            j = find_byte(self.buf, self.pos, limit, 10)
            stop = limit if j < 0 else j
            pieces.append(bytes(self.buf[self.pos:stop]))
            total += stop - self.pos
            if j >= 0:
                self.consumed_to(j + 1)
                self.line += 1
                return b"".join(pieces), False
            self.consumed_to(stop)
            if total > MAX_LINE_BYTES:
                return b"".join(pieces), True

    def skip_whitespace(self) -> bool:
        """Skip whitespace (counting lines); False when the file ends first."""
        while self.refill():
            pos, nl = skip_whitespace(self.buf, self.pos, self.end)
            self.line += nl
            self.consumed_to(pos)
            if pos < self.end:
                return True
        return False


def index_ptx(path: str, chunk_columns: int, *, block_bytes: int = 32 << 20) -> list[ScanHeader]:
    """Index a PTX file: parse every scan's header and find its column chunks.

    One pass over the bytes, read in blocks of ``block_bytes`` into two reused buffers (the next
    block is read while one is indexed), so memory does not depend on the file size. Token
    errors inside point lines are left for :func:`read_chunk`; the first point line of each
    scan is only split to count its values.

    Parameters
    ----------
    path : str
        A local path or an fsspec URL.
    chunk_columns : int
        Columns per chunk (the last chunk of a scan may have fewer).
    block_bytes : int
        Read size, bytes.

    Returns
    -------
    list of ScanHeader
        One per scan, in file order.

    Raises
    ------
    PTXFormatError
        An empty file or one holding only whitespace (line None), a bad header (control bytes,
        a count that is not a positive integer, a line without 3 or 4 numbers, cut short by the
        end of the file), a first point line with neither 4 nor 7 values, a truncated scan, or
        text after the last scan that does not start a valid header.
    """
    if int(chunk_columns) != chunk_columns or chunk_columns < 1:
        raise ValueError(f"chunk_columns must be a positive integer, not {chunk_columns!r}")
    if int(block_bytes) != block_bytes or block_bytes < 1:
        raise ValueError(f"block_bytes must be a positive integer, not {block_bytes!r}")
    path = str(path)
    scans: list[ScanHeader] = []
    with _ranges(path) as ranges:
        cur = _Cursor(ranges, int(block_bytes))
        while cur.skip_whitespace():
            scans.append(_index_scan(cur, path, len(scans), int(chunk_columns)))
        size = cur.base + cur.end
    if not scans:
        what = "file is empty" if size == 0 else "file holds only whitespace, no scan"
        raise PTXFormatError(path, None, what)
    return scans


def _index_scan(cur: _Cursor, path: str, index: int, chunk_columns: int) -> ScanHeader:
    h = _scan_header(cur, path, index)
    name = f"scan {index + 1}"
    data_line = h.data_line
    columns, rows = h.columns, h.rows
    total = columns * rows
    n_chunks = -(-columns // chunk_columns)
    offsets = np.empty(n_chunks + 1, dtype=np.int64)
    offsets[0] = h.chunk_offsets[0]

    def truncated(found: int) -> TruncatedScan:
        return _truncated(path, name, data_line, total, found)

    step = chunk_columns * rows
    done = 1
    n_out = 1
    if done == total or done % step == 0:
        offsets[n_out] = cur.offset
        n_out += 1
    while done < total:
        if not cur.refill():
            break
        pos, done, n_out = record_line_starts(
            cur.buf, cur.pos, cur.end, done, step, total, cur.base, offsets, n_out)
        cur.consumed_to(pos)
    cur.line = data_line + done
    if done < total:
        # end of file: a last line without LF still counts
        if cur.last_byte not in (-1, 10):
            done += 1
            if done == total:
                offsets[n_out] = cur.offset
                n_out += 1
        if done < total:
            raise truncated(done)
    if n_out != n_chunks + 1:  # pragma: no cover - guards the kernel's bookkeeping
        raise RuntimeError(f"index of {path} found {n_out - 1} chunks, expected {n_chunks}")
    return dataclasses.replace(h, chunk_columns=chunk_columns,
                               chunk_offsets=tuple(int(o) for o in offsets))


class TruncatedScan(PTXFormatError):
    """A scan whose file ends before its last point line (the line: the last one there is)."""


def _truncated(path: str, name: str, data_line: int, total: int, found: int) -> TruncatedScan:
    return TruncatedScan(
        path, data_line + found - 1,
        f"{name} is truncated: expected {total} point lines, file ends after {found}")


def _scan_header(cur: _Cursor, path: str, index: int) -> ScanHeader:
    """Parse the header of the scan at the cursor and its first point line (to count its
    values): the scan with one chunk of all its columns, of which only the start is known."""
    header_line = cur.line
    name = f"scan {index + 1}"
    at_file_start = cur.offset == 0

    def header(k: int) -> bytes:
        """Header line k (0-based) of this scan, checked to be text."""
        got = cur.readline()
        line_no = header_line + k
        if got is None:
            raise PTXFormatError(
                path, line_no - 1,
                f"header of {name} cut short by end of file: expected {HEADER_LINES} header "
                f"lines, found {k}")
        text, too_long = got
        if k == 0 and at_file_start and text.startswith(_UTF8_BOM):
            text = text[len(_UTF8_BOM):]
        _check_text(path, line_no, text, "the header", ascii_only=True)
        if too_long:
            raise PTXFormatError(path, line_no,
                                 f"header line is longer than {MAX_LINE_BYTES} bytes")
        return text

    # each line is parsed as soon as it is read, so a file that is not PTX at all is reported
    # at its first line rather than as a short header
    columns = _parse_count(path, header_line, header(0), "columns", index)
    rows = _parse_count(path, header_line + 1, header(1), "rows", index)
    position = _parse_numbers(path, header_line + 2, header(2), 3, "scanner position")
    axes = tuple(
        _parse_numbers(path, header_line + 3 + a, header(3 + a), 3, f"scanner {'xyz'[a]} axis")
        for a in range(3))
    matrix: list[float] = []
    for r in range(4):
        matrix.extend(_parse_numbers(path, header_line + 6 + r, header(6 + r), 4,
                                     f"matrix row {r + 1}"))

    data_line = header_line + HEADER_LINES
    data_start = cur.offset
    first = cur.readline()
    if first is None:
        raise _truncated(path, name, data_line, columns * rows, 0)
    text, too_long = first
    _check_text(path, data_line, text, "a point line")
    if too_long:
        raise PTXFormatError(path, data_line, f"point line is longer than {MAX_LINE_BYTES} bytes")
    n_values = len(text.split())
    if n_values not in (4, 7):
        raise PTXFormatError(path, data_line, f"line has {n_values} values, expected 4 or 7")
    return ScanHeader(
        path=path,
        index=index,
        columns=columns,
        rows=rows,
        scanner_position=position,  # type: ignore[arg-type]
        scanner_axes=axes,  # type: ignore[arg-type]
        matrix=tuple(matrix),
        header_line=header_line,
        data_line=data_line,
        n_values=n_values,
        chunk_columns=columns,
        chunk_offsets=(data_start,),
    )


_TEXT_BYTES = bytes(range(32, 127)) + b"\t\r"


def _check_text(path: str, line: int, text: bytes, where: str, *, ascii_only: bool = False) -> None:
    """Raise on control bytes (and, with ``ascii_only``, bytes >= 0x80) in one line."""
    bad = text.translate(None, delete=_TEXT_BYTES)
    for c in bad:
        if c < 32 or c == 127 or ascii_only:
            raise PTXFormatError(path, line,
                                 f"binary data (byte 0x{c:02x}) in {where}: this is not PTX text")


def _shown(text: bytes) -> str:
    s = text.strip().decode("latin-1")
    return s if len(s) <= 40 else s[:37] + "..."


def _parse_count(path: str, line: int, text: bytes, what: str, index: int) -> int:
    s = text.strip()
    if not s:
        raise PTXFormatError(path, line,
                             f"expected the number of {what} of scan {index + 1}, found an "
                             "empty line")
    if not _INT_RE.fullmatch(s) or int(s) <= 0:
        hint = " (or the end of the file)" if index > 0 and what == "columns" else ""
        raise PTXFormatError(path, line,
                             f"expected the number of {what} of scan {index + 1} (a positive "
                             f"integer){hint}, found {_shown(text)!r}")
    return int(s)


def _parse_numbers(path: str, line: int, text: bytes, count: int, what: str) -> tuple[float, ...]:
    try:
        values = parse_floats(text, max_count=count + 1)
    except TextParseError as e:
        raise PTXFormatError(path, line, f"{what}: {e.message}") from None
    if values.size != count:
        raise PTXFormatError(path, line,
                             f"{what} must have {count} numbers, found {values.size}")
    if not np.all(np.isfinite(values)):
        raise PTXFormatError(path, line, f"{what} has a value that is not finite: "
                                         f"{_shown(text)!r}")
    return tuple(float(v) for v in values)


# --------------------------------------------------------------------------- read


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
    (with ``origin`` only), as the offsets alone (``xyz`` None: 10 % less parse time).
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


# --------------------------------------------------------------------------- read on


@dataclass(frozen=True, slots=True)
class FileProbe:
    """The start of a PTX file (:func:`probe_ptx`): enough to read its first scan column run
    after column run, each from where the one before ended, without indexing it first."""

    #: the first scan's header, with one chunk of all its columns: ``chunk_offsets`` holds only
    #: the byte of its first point line
    header: ScanHeader
    size: int  #: bytes of the file
    line_bytes: float  #: bytes a point line takes, on average, in the lines the probe read
    #: where the probe saw more than whitespace after the first scan's lines (a small file
    #: read whole), else None
    text_after: int | None = None

    @property
    def data_start(self) -> int:
        return self.header.chunk_offsets[0]

    def one_scan_likely(self, factor: float = 1.5) -> bool:
        """Whether the file seems to hold one scan: nothing but whitespace after it where the
        probe saw its end, else a file no more than ``factor`` times what the scan's lines
        would take at :attr:`line_bytes` (a file of two like scans is twice that). A guess,
        which :func:`read_columns_from` checks at the scan's end (:class:`TextAfterScan`)."""
        if self.text_after is not None:
            return False
        guess = self.data_start + self.header.n_points * self.line_bytes
        return self.size <= factor * guess + 4096


#: bytes read by :func:`probe_ptx`
PROBE_BYTES = 1 << 20


def probe_ptx(path: str, block_bytes: int = PROBE_BYTES) -> FileProbe:
    """Parse the first scan's header and first point line, and measure the point lines that
    follow them in the first ``block_bytes`` of the file (the reader fetches the block after
    it too, ahead of need: two blocks in all).

    Raises
    ------
    PTXFormatError
        As :func:`index_ptx` for an empty file or a bad header or first point line.
    """
    path = str(path)
    fs, local_path = fsspec.core.url_to_fs(path)
    size = int(fs.size(local_path))
    with _ranges(path) as ranges:
        cur = _Cursor(ranges, int(block_bytes))
        if not cur.skip_whitespace():
            what = "file is empty" if size == 0 else "file holds only whitespace, no scan"
            raise PTXFormatError(path, None, what)
        header = _scan_header(cur, path, 0)
        start, total = header.chunk_offsets[0], header.n_points
        lines, stop, after = 1, cur.offset, None  # the first line: read by the header's parse
        if lines < total and cur.refill():
            end = np.empty(1, dtype=np.int64)
            pos, lines, found = record_line_starts(cur.buf, cur.pos, cur.end, lines, total,
                                                   total, cur.base, end, 0)
            if found:  # the whole scan is in the block: what follows it?
                stop = int(end[0])
                rest, _ = skip_whitespace(cur.buf, pos, cur.end)
                if rest < cur.end:
                    after = cur.base + rest
            else:
                last = rfind_byte(cur.buf, cur.pos, cur.end, 10)
                stop = cur.base + last + 1 if last >= 0 else cur.offset
    return FileProbe(header, size, (stop - start) / lines, after)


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


# --------------------------------------------------------------------------- write


def write_ptx(path: str, scans: Sequence[PTXScan], *, decimals: int = 6,
              crlf: bool = False) -> None:
    """Write scans to one PTX file (fixed-point decimals), atomically.

    Writes a temporary file next to ``path`` and renames it into place at the end, so a reader
    never sees a partial file. The same input always gives the same bytes.

    Parameters
    ----------
    path : str
        Local path or fsspec URL (on object stores the final move is a copy, not atomic).
    scans : sequence of PTXScan
        In scanner-frame coordinates; NaN coordinates are missing returns, written
        ``0 0 0 0.500000`` (plus `` 0 0 0`` with rgb).
    decimals : int
        Digits after the decimal point for point lines (1 to 12); header numbers are written
        with the shortest digits that read back exactly.
    crlf : bool
        CRLF line endings.

    Raises
    ------
    ValueError
        Arrays of the wrong shape or type, non-finite header values, no scan, a valid point
        that rounds to ``0 0 0`` (it would read back as missing) or a value not finite.
    """
    if not scans:
        raise ValueError("write_ptx needs at least one scan")
    if int(decimals) != decimals or not 1 <= decimals <= 12:
        raise ValueError(f"decimals must be an integer 1 to 12, not {decimals!r}")
    prepared = [_prepare(s, k) for k, s in enumerate(scans)]
    eol = b"\r\n" if crlf else b"\n"
    path = str(path)
    fs, fs_path = fsspec.core.url_to_fs(path)
    parent, name = os.path.split(fs_path)
    tmp = os.path.join(parent, f".{name}.{uuid.uuid4().hex[:12]}.tmp") if parent else \
        f".{name}.{uuid.uuid4().hex[:12]}.tmp"
    out = np.empty(WRITE_BUFFER_BYTES, dtype=np.uint8)
    mv = memoryview(out)
    try:
        with fs.open(tmp, "wb") as f:
            for k, (scan, xyz, inten, rgb) in enumerate(prepared):
                f.write(_header_text(scan, xyz.shape[:2], eol))
                flat = xyz.reshape(-1, 3)
                iflat = inten.reshape(-1)
                rflat = None if rgb is None else rgb.reshape(-1, 3)
                p = 0
                n = flat.shape[0]
                while p < n:
                    try:
                        p, nbytes = format_point_lines(flat, iflat, rflat, p, int(decimals),
                                                       bool(crlf), out)
                    except PointFormatError as e:
                        c, r = divmod(e.point, xyz.shape[1])
                        raise ValueError(f"scan {k + 1}, column {c}, row {r}: {e}") from None
                    f.write(mv[:nbytes])
        if isinstance(fs, LocalFileSystem):
            os.replace(tmp, fs_path)
        else:
            fs.mv(tmp, fs_path)
    except BaseException:
        with contextlib.suppress(Exception):
            fs.rm(tmp)
        raise


def _prepare(scan: PTXScan, k: int) -> tuple[PTXScan, np.ndarray, np.ndarray, np.ndarray | None]:
    where = f"scan {k + 1}"
    xyz = np.ascontiguousarray(scan.xyz, dtype=np.float64)
    if xyz.ndim != 3 or xyz.shape[2] != 3 or xyz.shape[0] < 1 or xyz.shape[1] < 1:
        raise ValueError(f"{where}: xyz must be (columns, rows, 3), not {xyz.shape}")
    grid = xyz.shape[:2]
    inten = np.ascontiguousarray(scan.intensity, dtype=np.float64)
    if inten.shape != grid:
        raise ValueError(f"{where}: intensity must be {grid}, not {inten.shape}")
    rgb = None
    if scan.rgb is not None:
        rgb = np.ascontiguousarray(scan.rgb)
        if rgb.dtype != np.uint8 or rgb.shape != (*grid, 3):
            raise ValueError(f"{where}: rgb must be {(*grid, 3)} uint8, not {rgb.shape} "
                             f"{rgb.dtype}")
    for what, arr, shape in (("matrix", scan.matrix, (4, 4)),
                             ("scanner_position", scan.scanner_position, (3,)),
                             ("scanner_axes", scan.scanner_axes, (3, 3))):
        a = np.asarray(arr, dtype=np.float64)
        if a.shape != shape or not np.all(np.isfinite(a)):
            raise ValueError(f"{where}: {what} must be {shape} finite numbers, not {a.shape}")
    return scan, xyz, inten, rgb


def _num(v: float) -> str:
    s = np.format_float_positional(float(v), unique=True, trim="-")
    return "0" if s == "-0" else s


def _header_text(scan: PTXScan, grid: tuple[int, ...], eol: bytes) -> bytes:
    m = np.asarray(scan.matrix, dtype=np.float64)
    axes = np.asarray(scan.scanner_axes, dtype=np.float64)
    lines = [str(grid[0]), str(grid[1]), " ".join(_num(v) for v in scan.scanner_position)]
    lines += [" ".join(_num(v) for v in axes[a]) for a in range(3)]
    lines += [" ".join(_num(v) for v in m[r]) for r in range(4)]
    return eol.join(s.encode("ascii") for s in lines) + eol
