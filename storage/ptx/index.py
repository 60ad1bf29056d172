"""The index pass over a PTX file (:func:`index_ptx`): one pass over the bytes in blocks read into
two reused buffers, every header parsed and checked, and where each chunk of columns starts.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from furnace_wall.storage import ptxchecks
from furnace_wall.storage.errors import PTXFormatError
from furnace_wall.storage.ptx.cursor import _Cursor, _ranges
from furnace_wall.storage.ptx.header import ScanHeader, TruncatedScan, _scan_header, _truncated
from furnace_wall.tasks.textparse import (
    record_line_starts,
)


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
            start, line = cur.offset, cur.line
            try:
                scans.append(_index_scan(cur, path, len(scans), int(chunk_columns)))
            except PTXFormatError as exc:  # a blank point line is reported where it is
                raise ptxchecks.blank_line_instead(path, scans, start, line, exc) from None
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
