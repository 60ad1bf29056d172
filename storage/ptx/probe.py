"""A quick look at a PTX file (:func:`probe_ptx`): its first header and the length of its first
point lines, read from its first bytes, to plan a read without an index.
"""

from __future__ import annotations

from dataclasses import dataclass

import fsspec
import numpy as np

from furnace_wall.storage.errors import PTXFormatError
from furnace_wall.storage.ptx.cursor import _Cursor, _ranges
from furnace_wall.storage.ptx.header import ScanHeader, _scan_header
from furnace_wall.tasks.textparse import (
    record_line_starts,
    rfind_byte,
    skip_whitespace,
)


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
        if self.data_start + 8 * self.header.n_points - 1 > self.size:
            return False  # its lines ("0 0 0 0" at least) cannot fit: the index says what is cut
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
