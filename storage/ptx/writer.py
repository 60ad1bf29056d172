"""Writing PTX files (:func:`write_ptx`): formatted with a numba kernel into a reused buffer,
written to a temporary file renamed into place.
"""

from __future__ import annotations

import contextlib
import os
import uuid
from collections.abc import Sequence

import fsspec
import numpy as np
from fsspec.implementations.local import LocalFileSystem

from furnace_wall.storage.ptx.header import PTXScan
from furnace_wall.tasks.textparse import (
    PointFormatError,
    format_point_lines,
)

#: bytes the writer formats before each write
WRITE_BUFFER_BYTES = 8 << 20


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
