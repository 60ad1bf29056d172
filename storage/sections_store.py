"""The wireframe's section points in a furnace store: ``sections/`` (``FurnaceStore.sections``).

``sections/xyz`` (n, 3) float32 offsets from the group's ``origin`` attribute (as ``points/``),
CSR by plane: ``plane`` (n,) int32 plane index i, whose height is (k0 + i) * interval_m, ``scan``
(n,) int16 scan index k and ``offsets`` (planes + 1,) int64. A task writes one ``chunk_points``
unit of whole Zarr chunks.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import zarr

from furnace_wall.storage.encoding import BULK_CODECS, DENSE, POINT_DTYPE, dense, from_stored
from furnace_wall.storage.errors import StoreError

#: largest Zarr chunk of the sections arrays, points (a task writes several)
SECTION_READ_POINTS = 262144


@dataclass(frozen=True, slots=True)
class SectionLayout:
    """Where plane i of the section arrays lies: heights and CSR offsets."""

    interval_m: float
    k0: int
    offsets: np.ndarray

    @property
    def n_planes(self) -> int:
        return int(self.offsets.size - 1)

    @property
    def n_points(self) -> int:
        return int(self.offsets[-1])

    def plane_z(self) -> np.ndarray:
        """World height (metres) of every plane."""
        return (self.k0 + np.arange(self.n_planes)) * self.interval_m


def inner_chunk(unit: int, most: int) -> int:
    """The largest divisor of ``unit`` that is at most ``most`` (and not under most / 16; else
    ``unit`` itself)."""
    if unit <= most:
        return unit
    for k in range(-(-unit // most), 16 * (-(-unit // most)) + 1):
        if unit % k == 0:
            return unit // k
    return unit


class SectionArrays:
    """The ``sections/`` group of one store handle."""

    def __init__(self, url: str, root: zarr.Group) -> None:
        self.url = url
        self.root = root

    def create(self, n_points: int, offsets: np.ndarray, *, interval_m: float, k0: int,
               chunk_points: int, origin: Sequence[float]) -> None:
        """Create ``sections/``; ``origin`` (world metres) is what its points are offsets from
        (float32, as ``points/``, which the circle fits read as they are, faster than float64
        world metres: benchmarks/README.md, "Costs that shaped the design", the store)."""
        chunk = max(1, min(chunk_points, max(n_points, 1)))
        g = self.root.create_group("sections", overwrite=True, attributes={
            "interval_m": float(interval_m), "k0": int(k0), "chunk_points": int(chunk),
            "origin": [float(v) for v in origin]})
        # a task writes one chunk_points unit; readers (the fit's plane groups, ~0.5 M points)
        # read ranges that straddle units, so a unit is several Zarr chunks of at most
        # SECTION_READ_POINTS and a range read decodes little more than it needs (shards of
        # small chunks measured no faster to read and slower to write)
        inner = inner_chunk(chunk, SECTION_READ_POINTS)
        g.create_array("xyz", shape=(n_points, 3), chunks=(inner, 3), dtype=POINT_DTYPE,
                       compressors=BULK_CODECS, config=DENSE, dimension_names=("point", "xyz"))
        g.create_array("plane", shape=(n_points,), chunks=(inner,), dtype="i4",
                       compressors=BULK_CODECS, config=DENSE, dimension_names=("point",))
        g.create_array("scan", shape=(n_points,), chunks=(inner,), dtype="i2",
                       compressors=BULK_CODECS, config=DENSE, dimension_names=("point",))
        off = g.create_array("offsets", shape=offsets.shape, chunks=offsets.shape, dtype="i8",
                             dimension_names=("plane_edge",))
        off[:] = offsets

    def layout(self) -> SectionLayout:
        """The planes' heights and CSR offsets."""
        try:
            g = self.root["sections"]
        except KeyError as exc:
            raise StoreError(f"{self.url}: no sections (run the sections stage first)") from exc
        return SectionLayout(float(g.attrs["interval_m"]), int(g.attrs["k0"]),
                             np.asarray(g["offsets"][:]))

    def chunk_points(self) -> int:
        """Points a task writes (whole Zarr chunks of the sections arrays)."""
        return int(self.root["sections"].attrs["chunk_points"])

    def array_chunk(self) -> int:
        """Points per Zarr chunk of the sections arrays (divides ``chunk_points``)."""
        return int(self.root["sections/xyz"].chunks[0])

    def write(self, start: int, offsets: np.ndarray, plane: np.ndarray,
              scan: np.ndarray) -> None:
        """Section points [start, start + len(offsets)), as
        :func:`~furnace_wall.storage.encoding.to_stored` gives them for :meth:`origin`."""
        if offsets.dtype != POINT_DTYPE:
            raise ValueError(f"section points are stored as {np.dtype(POINT_DTYPE)} offsets "
                             f"(to_stored), not {offsets.dtype}")
        g = self.root["sections"]
        stop = start + offsets.shape[0]
        dense(g["xyz"])[start:stop] = offsets
        dense(g["plane"])[start:stop] = plane
        dense(g["scan"])[start:stop] = scan

    def origin(self) -> tuple[float, ...]:
        """The world origin of the stored section points."""
        return tuple(float(v) for v in self.root["sections"].attrs["origin"])

    def read_offsets(self, start: int, stop: int) -> tuple[np.ndarray, tuple[float, ...]]:
        """Section points [start, stop) as stored (float32 offsets, (n, 3)) and their origin:
        for readers that work relative to a point of their own anyway (the circle fits)."""
        g = self.root["sections"]
        o = g.attrs["origin"]
        if stop <= start:
            return np.empty((0, 3), dtype=POINT_DTYPE), tuple(float(v) for v in o)
        return np.asarray(g["xyz"][start:stop]), tuple(float(v) for v in o)

    def read(self, start: int, stop: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(xyz in world metres, float64; plane; scan) of section points [start, stop)."""
        g = self.root["sections"]
        if stop <= start:
            return np.empty((0, 3)), np.empty(0, np.int32), np.empty(0, np.int16)
        return (from_stored(g["xyz"][start:stop], g.attrs["origin"]),
                np.asarray(g["plane"][start:stop]), np.asarray(g["scan"][start:stop]))
