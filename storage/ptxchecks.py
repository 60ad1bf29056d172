"""Checks of PTX structure that the index pass makes on bad input: header counts no scanner makes
(before anything is sized by them), and blank lines among the point lines, reported as the
point parser reports them.

A blank line among a scan's point lines shifts every line after it by one: the index pass,
which only counts lines, then finds a bad header after the scan (or a truncated scan) far from
the damage, while a read that parses the lines finds the empty line itself. On such an error
the index pass looks for the first blank line among the points it has counted and reports that
line instead, with the point parser's own words, so every way of reading the same bytes gives
the same answer, at the line to mend.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

import fsspec

from furnace_wall.storage.errors import PTXFormatError

#: most columns, or rows, a scan may have: 100 times what scanners make (tens of thousands),
#: small enough that an index of one entry a column stays tens of MB
MAX_GRID_COUNT = 1 << 22
#: most points a scan may have (a whole furnace is ~4.5e8 over 12 scans)
MAX_SCAN_POINTS = 1 << 34
#: the point parser's message for an empty line (``furnace_wall.tasks.textparse``)
EMPTY_LINE = "line has 0 values, expected 4 or 7"

_BLANK_LINE = re.compile(rb"(?m)^[ \t\r]*\n")
_TEXT = re.compile(rb"[^ \t\r\n]")
_BLOCK = 16 << 20


def check_count(path: str, line: int, what: str, index: int, value: int) -> None:
    """Refuse a header count past :data:`MAX_GRID_COUNT` (PTXFormatError at its line)."""
    if value > MAX_GRID_COUNT:
        raise PTXFormatError(path, line, f"{value} {what} for scan {index + 1}: more than the "
                             f"{MAX_GRID_COUNT} a scan can have (not a PTX header?)")


def check_points(path: str, line: int, index: int, columns: int, rows: int) -> None:
    """Refuse a grid of more than :data:`MAX_SCAN_POINTS` points (at the rows line)."""
    if columns * rows > MAX_SCAN_POINTS:
        raise PTXFormatError(path, line, f"{columns} x {rows} points for scan {index + 1}: more "
                             f"than the {MAX_SCAN_POINTS} a scan can have")


def _first_blank(path: str, start: int, stop: int | None, first_line: int,
                 text_after: bool) -> int | None:
    """The 1-based number of the first whitespace-only line in bytes [start, stop) of the file
    (which begin at line ``first_line``); with ``text_after``, only one that text follows.

    Read in blocks of whole lines (memory does not grow with the file)."""
    fs, p = fsspec.core.url_to_fs(path)
    line, carry, blank = first_line, b"", None
    with fs.open(p, "rb") as f:
        f.seek(start)
        pos = start
        while True:
            n = _BLOCK if stop is None else min(_BLOCK, stop - pos)
            block = f.read(n) if n > 0 else b""
            pos += len(block)
            data = carry + block
            cut = data.rfind(b"\n") + 1 if block else len(data)
            whole, carry = data[:cut], data[cut:]
            if blank is None:
                m = _BLANK_LINE.search(whole)
                if m is not None:
                    blank = line + whole.count(b"\n", 0, m.start())
                    if not text_after:
                        return blank
                    whole = whole[m.end():]
            if blank is not None and _TEXT.search(whole):
                return blank
            line += whole.count(b"\n")
            if not block:
                return None


def blank_line_instead(path: str, scans: Sequence[object], header_start: int,
                       header_line: int, exc: PTXFormatError) -> PTXFormatError:
    """The error to report for ``exc``, raised while indexing the scan whose header starts at
    byte ``header_start`` (line ``header_line``) after ``scans`` (their ScanHeaders): the first
    blank line among the points counted so far, if there is one, else ``exc``."""
    from furnace_wall.storage.ptx import TruncatedScan

    for h in scans:
        line = _first_blank(path, int(h.chunk_offsets[0]), int(h.chunk_offsets[-1]),
                            int(h.data_line), False)
        if line is not None:
            return PTXFormatError(path, line, EMPTY_LINE)
    if isinstance(exc, TruncatedScan):
        line = _first_blank(path, header_start, None, header_line, True)
        if line is not None:
            return PTXFormatError(path, line, EMPTY_LINE)
    return exc
