"""How the store's bulk arrays are encoded: points as float32 offsets from an origin, the codecs,
whole-chunk writes, and the URL of a store as a file system and a path.

Shared by the points (``points_store``), the sections (``sections_store``), the maps and the
change maps; nothing here opens a store.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import fsspec
import numpy as np
import zarr
from zarr.codecs import BloscCodec, BloscShuffle

#: fast codecs for bulk float data (the v3 default zstd is several times slower to write and
#: read: benchmarks/README.md, "Costs that shaped the design")
BULK_CODECS = (BloscCodec(cname="lz4", clevel=5, shuffle=BloscShuffle.shuffle),)
#: the stored points: float32 offsets from a per-scan origin, the scan's registration translation
#: to the millimetre (a scanner sees at most tens of metres, where a float32 offset is within 2 um
#: of the parsed float64; PTX text holds 1 um). lz4 does little for noisy float64 mantissas, so
#: float32 offsets make smaller chunks that are written and read faster (benchmarks/README.md,
#: "Costs that shaped the design", the store).
POINT_DTYPE = np.float32

#: the bulk arrays' chunks are written whatever they hold: Zarr's check for a chunk of nothing
#: but the fill value (to leave it out) is one more pass over every chunk it writes (a large part
#: of a chunk's write: benchmarks/README.md, the store); a chunk of missing returns written as NaN
#: reads as one left out
DENSE = {"write_empty_chunks": True}


def dense(a: Any) -> zarr.Array:
    """``a`` with :data:`DENSE`'s config: the runtime config given at creation is not kept in the
    metadata, so a reopened array would test every chunk it writes again."""
    return a.with_config(DENSE)


def registration_origin(matrix: np.ndarray) -> tuple[float, float, float]:
    """The origin of a scan's stored points: the translation of its registration matrix
    (world = [x y z 1] . M), rounded to the millimetre."""
    t = np.round(np.asarray(matrix, dtype=np.float64).reshape(4, 4)[3, :3], 3)
    return (float(t[0]), float(t[1]), float(t[2]))


def to_stored(xyz: np.ndarray, origin: Sequence[float]) -> np.ndarray:
    """World points (..., 3) float64 as ``points/<k>/xyz`` stores them (the float64 difference
    rounded to float32, in one pass)."""
    out = np.empty(np.shape(xyz), dtype=POINT_DTYPE)
    np.subtract(xyz, np.asarray(origin, dtype=np.float64), out=out, dtype=np.float64,
                casting="unsafe")
    return out


def from_stored(offsets: np.ndarray, origin: Sequence[float]) -> np.ndarray:
    """Stored points back to world metres, float64 (exactly what every reader of the store
    sees, and what the PTX parser gives with an origin, so points sliced at ingest and points
    read back agree bit for bit)."""
    return np.add(offsets, np.asarray(origin, dtype=np.float64), dtype=np.float64)


def fs_and_path(url: str) -> tuple[fsspec.AbstractFileSystem, str]:
    """The file system and the path of a store's URL (a local path or an fsspec URL)."""
    fs, path = fsspec.core.url_to_fs(str(url))
    return fs, path


def is_local(fs: fsspec.AbstractFileSystem) -> bool:
    """Whether ``fs`` is the local file system (read and written past fsspec's layers)."""
    from fsspec.implementations.local import LocalFileSystem

    return isinstance(fs, LocalFileSystem)
