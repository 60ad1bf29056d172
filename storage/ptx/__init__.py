"""PTX files: index (byte offsets of column chunks), read chunks to world points, write scans.

A PTX file holds one or more scans, each a 10-line header (columns, rows, scanner position,
three scanner axes, the 4 x 4 registration matrix one row a line) and ``columns * rows`` point
lines, column after column: line ``i`` of a scan is column ``i // rows``, row ``i % rows``. A
point line is ``x y z intensity`` or ``x y z intensity r g b`` in the scanner frame; world is the
row vector ``[x y z 1] . M`` in float64. ``0 0 0 ...`` is a missing return: it keeps its grid
cell with NaN coordinates and intensity.

:func:`index_ptx` (:mod:`~furnace_wall.storage.ptx.index`) makes one pass over the bytes in blocks
read into two reused buffers (memory does not grow with the file), parses and checks every
header (:mod:`~furnace_wall.storage.ptx.header`) and records where each chunk of
``chunk_columns`` columns starts, so :func:`read_chunk` (:mod:`~furnace_wall.storage.ptx.read`)
can later seek and parse exactly one chunk (memory proportional to the chunk);
:func:`read_columns_from` reads on without an index, from a :func:`probe_ptx` of the file's
first bytes (:mod:`~furnace_wall.storage.ptx.probe`). :func:`write_ptx`
(:mod:`~furnace_wall.storage.ptx.writer`) formats with a numba kernel into a reused buffer and
renames a temporary file into place.

Bad input raises :class:`~furnace_wall.storage.errors.PTXFormatError` with the file, the 1-based line and what
is wrong: header and truncation problems from :func:`index_ptx`, bad tokens from
:func:`read_chunk`. Scans are counted from 1 in messages ("scan 1 is truncated"), from 0 in
:attr:`ScanHeader.index`. Leniencies, on purpose: blank lines before a header and whitespace at
the end of the file are skipped; a UTF-8 byte-order mark at the start is ignored; CR is
whitespace anywhere; colours may be written as decimals (rounded). Files are opened with
fsspec, so URLs (``s3://...``) work where fsspec has the backend.
"""

from furnace_wall.storage.ptx.cursor import MAX_LINE_BYTES
from furnace_wall.storage.ptx.header import HEADER_LINES, PTXScan, ScanChunk, ScanHeader, TruncatedScan
from furnace_wall.storage.ptx.index import index_ptx
from furnace_wall.storage.ptx.probe import PROBE_BYTES, FileProbe, probe_ptx
from furnace_wall.storage.ptx.read import (
    FIRST_PIECE_BYTES,
    LONGEST_POINT_LINE,
    PARSE_PIECE_BYTES,
    TextAfterScan,
    read_chunk,
    read_columns,
    read_columns_from,
    read_scan,
)
from furnace_wall.storage.ptx.writer import WRITE_BUFFER_BYTES, write_ptx

__all__ = [
    "FIRST_PIECE_BYTES",
    "HEADER_LINES",
    "LONGEST_POINT_LINE",
    "MAX_LINE_BYTES",
    "PARSE_PIECE_BYTES",
    "PROBE_BYTES",
    "WRITE_BUFFER_BYTES",
    "FileProbe",
    "PTXScan",
    "ScanChunk",
    "ScanHeader",
    "TextAfterScan",
    "TruncatedScan",
    "index_ptx",
    "probe_ptx",
    "read_chunk",
    "read_columns",
    "read_columns_from",
    "read_scan",
    "write_ptx",
]
