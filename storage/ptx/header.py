"""PTX scan headers and records: the 10 header lines parsed and checked, a scan's header
(:class:`ScanHeader`), a chunk of its points (:class:`ScanChunk`) and a whole scan
(:class:`PTXScan`).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from furnace_wall.storage import ptxchecks
from furnace_wall.storage.errors import PTXFormatError
from furnace_wall.storage.ptx.cursor import MAX_LINE_BYTES, _Cursor
from furnace_wall.tasks.textparse import (
    TextParseError,
    parse_floats,
)

HEADER_LINES = 10


_INT_RE = re.compile(rb"\+?[0-9]+")
_UTF8_BOM = b"\xef\xbb\xbf"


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
    ptxchecks.check_points(path, header_line + 1, index, columns, rows)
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
    ptxchecks.check_count(path, line, what, index, int(s))  # before anything is sized by it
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
