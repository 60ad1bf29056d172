"""Tables in the store: one Zarr group of 1-D arrays along one dimension, which
``xarray.open_zarr(store, group=...)`` opens as a Dataset and ``.to_dataframe()`` makes a
pandas table.

The regions of a method (``regions/<method>``) are such a table along ``region``, one array a
column (:data:`REGION_COLUMNS`: the unit of each in its ``units`` attribute and in its name),
beside the group's ``regions`` attribute, which keeps the same records as a list for readers of
the attributes. ``bbox`` is split into its four numbers: a column holds one unit.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import zarr

__all__ = ["MATCH_COLUMNS", "REGION_COLUMNS", "Column", "flat_region", "read_table",
           "write_region_table", "write_table"]

#: the dimension of the regions table
REGION_DIM = "region"


@dataclass(frozen=True, slots=True)
class Column:
    """One column of a table: its name, dtype, unit (CF/UDUNITS spelling, "1" for counts) and
    description."""

    name: str
    dtype: str
    units: str | None
    long_name: str


#: the regions table's columns, in order (also the CSV, JSON and Parquet outputs')
REGION_COLUMNS = (
    Column("id", "int32", None, "region number, 1 = largest volume"),
    Column("kind", "str", None, "wearing (away from the axis) or scaffolding (towards it)"),
    Column("area_m2", "float64", "m2", "area of the filled footprint on the reference surface"),
    Column("mean_depth_m", "float64", "m", "area-weighted mean depth of the observed pixels"),
    Column("max_depth_m", "float64", "m", "largest depth of the observed pixels"),
    Column("volume_m3", "float64", "m3", "material added (scaffolding) or lost (wearing)"),
    Column("centroid_theta_rad", "float64", "rad", "area-weighted centroid, angle round the axis"),
    Column("centroid_z_m", "float64", "m", "area-weighted centroid, height along the axis"),
    Column("theta_min_rad", "float64", "rad",
           "footprint's first pixel edge round the axis (greater than theta_max_rad when the "
           "region crosses theta = 0)"),
    Column("z_min_m", "float64", "m", "footprint's lowest pixel edge along the axis"),
    Column("theta_max_rad", "float64", "rad", "footprint's last pixel edge round the axis"),
    Column("z_max_m", "float64", "m", "footprint's highest pixel edge along the axis"),
    Column("n_pixels", "int64", "1", "observed pixels of the region"),
    Column("n_filled", "int64", "1", "unobserved pixels counted in the region's footprint"),
)


#: the dimension of a change store's table of regions across campaigns
MATCH_DIM = "match"


def _pair_columns(stem: str, units: str, what: str) -> tuple[Column, ...]:
    suffix = "_" + units
    return (Column(f"{stem}_baseline{suffix}", "float64", units, f"{what} in the baseline "
                   "(its own table; NaN = no baseline region)"),
            Column(f"{stem}_current{suffix}", "float64", units, f"{what} in the current "
                   "campaign (its own table; NaN = no current region)"),
            Column(f"{stem}_change{suffix}", "float64", units,
                   f"{what}, current minus baseline (a missing side counts 0)"))


#: the region-change table's columns (``regions/<pair>`` of a change store), in order (also the
#: CSV and JSON outputs'); positions are in the baseline's map frame
MATCH_COLUMNS = (
    Column("match", "int32", None, "row number"),
    Column("status", "str", None, "new, grown, stable, shrunk, repaired or unmeasured"),
    Column("kind", "str", None, "wearing or scaffolding"),
    Column("baseline_id", "int32", None, "region id in the baseline's table, 0 = none"),
    Column("current_id", "int32", None, "region id in the current campaign's table, 0 = none"),
    Column("centroid_theta_rad", "float64", "rad",
           "centroid in the baseline's frame (the current region's when there is one)"),
    Column("centroid_z_m", "float64", "m", "centroid height in the baseline's frame"),
    Column("overlap", "float64", "1", "overlap of the two footprints as a share of the smaller"),
    *_pair_columns("area", "m2", "area"),
    *_pair_columns("max_depth", "m", "largest depth"),
    *_pair_columns("mean_depth", "m", "mean depth"),
    *_pair_columns("volume", "m3", "volume"),
    Column("cells", "int64", "1", "observed change cells of the union of the footprints"),
    Column("growth_mean_m", "float64", "m",
           "mean change over the footprint, + = deeper wear or thicker scaffolding"),
    Column("growth_max_m", "float64", "m", "largest growth of a cell of the footprint"),
    Column("growth_volume_m3", "float64", "m3", "growth summed over the footprint's cells"),
    Column("growth_lod_m", "float64", "m", "level of detection (95 %) of growth_mean_m"),
)


def flat_region(record: Mapping[str, Any]) -> dict[str, Any]:
    """A region record with ``bbox`` as its four columns, in :data:`REGION_COLUMNS` order."""
    t0, z0, t1, z1 = record["bbox"]
    row = {**record, "theta_min_rad": t0, "z_min_m": z0, "theta_max_rad": t1, "z_max_m": z1}
    return {c.name: row.get(c.name) for c in REGION_COLUMNS}


def _values(col: Column, rows: Sequence[Mapping[str, Any]]) -> np.ndarray:
    if col.dtype == "str":
        return np.array([str(r[col.name]) for r in rows], dtype=object)
    if col.dtype.startswith("float"):
        return np.array([math.nan if r[col.name] is None else float(r[col.name]) for r in rows],
                        dtype=col.dtype)
    return np.array([int(r[col.name]) for r in rows], dtype=col.dtype)


def write_table(group: zarr.Group, columns: Sequence[Column], rows: Sequence[Mapping[str, Any]],
                dim: str) -> None:
    """Write ``rows`` (records with the keys of ``columns``) as one 1-D array per column of
    ``group`` along ``dim``, replacing arrays of these names."""
    n = len(rows)
    for col in columns:
        attrs: dict[str, Any] = {"long_name": col.long_name}
        if col.units is not None:
            attrs["units"] = col.units
        dtype: Any = str if col.dtype == "str" else col.dtype
        # one chunk: a table is small (tens of rows); a chunk of size 0 is not allowed
        arr = group.create_array(col.name, shape=(n,), chunks=(max(n, 1),), dtype=dtype,
                                 dimension_names=(dim,), attributes=attrs, overwrite=True)
        if n:
            arr[:] = _values(col, rows)


def write_region_table(group: zarr.Group, regions: Sequence[Mapping[str, Any]]) -> None:
    """Write ``regions`` (records as the regions stage makes them) as arrays of ``group``.

    Parameters
    ----------
    group : zarr.Group
        The table's group (``regions/<method>``), writable; its arrays of these names are
        replaced.
    regions : sequence of mapping
        One record per region, with the keys of :data:`REGION_COLUMNS` (``bbox`` as one list of
        four).
    """
    write_table(group, REGION_COLUMNS, [flat_region(r) for r in regions], REGION_DIM)


def read_table(group: zarr.Group, columns: Sequence[Column]) -> list[dict[str, Any]]:
    """The rows of a table group as records (Python scalars), columns in ``columns`` order."""
    data = {c.name: np.asarray(group[c.name][:]) for c in columns}
    n = len(next(iter(data.values()))) if data else 0
    return [{c.name: data[c.name][i].item() if hasattr(data[c.name][i], "item")
             else data[c.name][i] for c in columns} for i in range(n)]


def regions_parquet(regions: Sequence[Mapping[str, Any]]) -> bytes:
    """The regions table as a Parquet file's bytes (:data:`REGION_COLUMNS`, ``units`` of each
    column in its field metadata). Needs pyarrow.

    Raises
    ------
    StoreError
        When pyarrow is not installed.
    """
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        from furnace_wall.storage.errors import StoreError

        raise StoreError("parquet: the Parquet output needs pyarrow (pip install "
                         "'furnace-wall[tables]')") from None
    rows = [flat_region(r) for r in regions]
    types = {"int32": pa.int32(), "int64": pa.int64(), "float64": pa.float64(),
             "str": pa.string()}
    fields = [pa.field(c.name, types[c.dtype], metadata={"units": c.units or "",
                                                           "long_name": c.long_name})
              for c in REGION_COLUMNS]
    arrays = [pa.array(_values(c, rows).tolist(), type=types[c.dtype]) for c in REGION_COLUMNS]
    table = pa.Table.from_arrays(arrays, schema=pa.schema(fields))
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    return bytes(sink.getvalue().to_pybytes())
