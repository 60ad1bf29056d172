"""The scans' points in a furnace store: ``points/<k>/`` (``FurnaceStore.points``).

``points/<k>/xyz`` holds (columns, rows, 3) float32 offsets from the group's ``origin``
attribute (world = origin + xyz in float64; NaN = a missing return), ``intensity`` (columns, rows)
float32 and ``rgb`` (columns, rows, 3) uint8 when the scan has colours. Each ingest task writes
whole chunks of columns.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import zarr

from furnace_wall.storage.encoding import BULK_CODECS, DENSE, POINT_DTYPE, dense, from_stored
from furnace_wall.storage.errors import StoreError


class ScanPoints:
    """The ``points/`` group of one store handle."""

    def __init__(self, url: str, root: zarr.Group) -> None:
        self.url = url
        self.root = root

    def create(
        self,
        k: int,
        *,
        columns: int,
        rows: int,
        chunk_columns: int,
        has_rgb: bool,
        origin: Sequence[float],
        attrs: Mapping[str, Any],
    ) -> None:
        """Create ``points/<k>`` with its arrays (no data written yet; an old one is replaced);
        ``origin`` (world metres) is what its stored points are offsets from."""
        # the attributes go with the group's creation: one metadata write, not two
        g = self.root.create_group(f"points/{k}", overwrite=True, attributes={
            **dict(attrs), "origin": [float(v) for v in origin]})
        g.create_array(
            "xyz", shape=(columns, rows, 3), chunks=(chunk_columns, rows, 3), dtype=POINT_DTYPE,
            fill_value=np.nan, compressors=BULK_CODECS, config=DENSE,
            dimension_names=("column", "row", "xyz"),
            overwrite=True,
        )
        g.create_array(
            "intensity", shape=(columns, rows), chunks=(chunk_columns, rows), dtype="f4",
            fill_value=np.nan, compressors=BULK_CODECS, config=DENSE,
            dimension_names=("column", "row"),
            overwrite=True,
        )
        if has_rgb:
            g.create_array(
                "rgb", shape=(columns, rows, 3), chunks=(chunk_columns, rows, 3), dtype="u1",
                fill_value=0, compressors=BULK_CODECS, config=DENSE,
                dimension_names=("column", "row", "rgb"),
                overwrite=True,
            )

    def count(self) -> int:
        """Scans in the store."""
        if "points" not in self.root:
            return 0
        return len(list(self.root["points"].group_keys()))

    def group(self, k: int) -> zarr.Group:
        """The group ``points/<k>`` (its attributes: the scan's header, ``origin``)."""
        try:
            return self.root[f"points/{k}"]  # type: ignore[return-value]
        except KeyError as exc:
            raise StoreError(f"{self.url}: no scan points/{k}") from exc

    def write(
        self,
        k: int,
        c0: int,
        xyz: np.ndarray,
        intensity: np.ndarray,
        rgb: np.ndarray | None,
    ) -> None:
        """Write whole chunks of columns starting at column ``c0`` (chunk-aligned); ``xyz`` as
        :func:`~furnace_wall.storage.encoding.to_stored` gives it for the scan's origin."""
        if xyz.dtype != POINT_DTYPE:
            raise ValueError(f"points are stored as {np.dtype(POINT_DTYPE)} offsets (to_stored), "
                             f"not {xyz.dtype}")
        g = self.group(k)
        c1 = c0 + xyz.shape[0]
        dense(g["xyz"])[c0:c1] = xyz
        dense(g["intensity"])[c0:c1] = intensity
        if rgb is not None and "rgb" in g:
            dense(g["rgb"])[c0:c1] = rgb

    def read_xyz(self, k: int, c0: int, c1: int) -> np.ndarray:
        """World coordinates of columns [c0, c1) of scan k, (c1 - c0, rows, 3) float64."""
        g = self.group(k)
        return from_stored(g["xyz"][c0:c1], self.origin(k, g))

    def read_offsets(self, k: int, c0: int, c1: int) -> tuple[np.ndarray, tuple[float, ...]]:
        """Columns [c0, c1) of scan k as stored (float32 offsets, (c1 - c0, rows, 3)) and their
        origin: for readers that take the points to a frame of their own anyway (the
        rasteriser), without a float64 copy of every point."""
        g = self.group(k)
        return np.asarray(g["xyz"][c0:c1]), self.origin(k, g)

    def origin(self, k: int, group: zarr.Group | None = None) -> tuple[float, float, float]:
        """The world origin of scan k's stored points."""
        g = self.group(k) if group is None else group
        o = g.attrs["origin"]
        return (float(o[0]), float(o[1]), float(o[2]))

    def shape(self, k: int) -> tuple[int, int, int]:
        """(columns, rows, chunk_columns) of scan k."""
        a = self.group(k)["xyz"]
        return int(a.shape[0]), int(a.shape[1]), int(a.chunks[0])
