"""Tests of the regions stage on a hand-built store: bands, merge, the stored table, output."""

from __future__ import annotations

import csv
import io
import json
import math

import numpy as np
import pytest

from furnace_wall.pipeline.config import JobConfig
from furnace_wall.pipeline.runner import Runner
from furnace_wall.pipeline.stages.regions import (
    CSV_COLUMNS,
    compute_regions,
    format_regions,
    plan_regions,
    read_band,
    regions_settings,
    regions_table,
    run_regions,
)
from furnace_wall.storage import maps
from furnace_wall.storage.errors import StoreError
from furnace_wall.storage.store import FurnaceStore
from furnace_wall.tasks.profile import Segment
from furnace_wall.tasks.pyramid import pyramid_shapes
from furnace_wall.tasks.regions import RegionGrid, RegionRule, regions_of_map
from furnace_wall.tasks.surfaces.nominal import FittedSegment, NominalSurface

RADIUS_M = 3.0
N_Z, N_THETA = 300, 1300          # not multiples of the 128-pixel chunks
PIXEL_Z_M = 0.01
Z_MIN_M = 1.0
CHUNK = 128


def difference_map() -> np.ndarray:
    d = np.random.default_rng(0).normal(0.0, 0.003, (N_Z, N_THETA)).astype(np.float32)
    d[50:100, 200:300] = 0.08                       # wearing, with a NaN hole
    d[70:80, 230:260] = np.nan
    d[150:200, 1250:] = -0.07                       # scaffolding across theta = 0
    d[150:200, :30] = -0.07
    d[250:290, 600:700] = 0.06                      # wearing across a band border (640)
    d[10:12, 900:902] = 0.09                        # too small to keep
    return d


def cylinder_surface() -> NominalSurface:
    seg = Segment("cylinder", 0.0, 5.0, {"radius": RADIUS_M})
    return NominalSurface([FittedSegment(seg, (0.0, 0.0), math.nan, 0, True)])


@pytest.fixture
def store(tmp_path):
    url = str(tmp_path / "bf.zarr")
    st = FurnaceStore.create(url, attrs={"axis": {"point": [0.0, 0.0, 0.0],
                                                  "direction": [0.0, 0.0, 1.0]}})
    shapes = pyramid_shapes((N_Z, N_THETA), maps.TILE)
    levels = maps.level_geometry(shapes, z_min_m=Z_MIN_M, pixel_z_m=PIXEL_Z_M,
                                 pixel_theta_rad=2 * math.pi / N_THETA)
    maps.create_map(st, "nominal", levels, chunk=CHUNK)
    d = difference_map()
    for r in range(0, N_Z, CHUNK):
        for c in range(0, N_THETA, CHUNK):
            maps.write_block(st, "nominal", 0, r, c, d[r:r + CHUNK, c:c + CHUNK])
            # a point in every observed pixel, as the raster stage counts them
            maps.write_counts(st, "nominal", r, c, np.isfinite(d[r:r + CHUNK, c:c + CHUNK]))
    st.write_reference("nominal", cylinder_surface().to_params())
    return st


def config(url: str) -> JobConfig:
    return JobConfig(scans=("unused.ptx",), store=url, methods=("nominal",))


def test_read_band_wraps_theta(store):
    d = difference_map()
    block = read_band(store, "nominal", 0, 128, 6, N_THETA)
    np.testing.assert_array_equal(block, d[:, np.r_[N_THETA - 6:N_THETA, 0:134]])
    block = read_band(store, "nominal", 1280, 1300, 6, N_THETA)
    np.testing.assert_array_equal(block, d[:, np.r_[1274:1300, 0:6]])


def test_plan_uses_whole_chunks(store):
    plan = plan_regions(store, "nominal", n_workers=2)
    assert plan.rule.gap_px == 3                  # 2.5 cm of 1 cm pixels
    assert plan.rule.min_depth_m == 0.05
    widths = [c1 - c0 for c0, c1 in plan.bands]
    assert all(w % CHUNK == 0 for w in widths[:-1])
    assert plan.bands[0][0] == 0
    assert plan.bands[-1][1] == N_THETA
    assert len(plan.bands) >= 4                   # two bands a worker


def test_run_regions_writes_the_table(store):
    with Runner("sync") as runner:
        info = run_regions(config(store.url), store, runner)
    assert info["regions_nominal"] == 3
    reopened = FurnaceStore.open(store.url)
    assert info["labelled_pixels_nominal"] == sum(r["n_pixels"] + r["n_filled"]
                                                  for r in regions_table(reopened, "nominal"))
    attrs = dict(reopened.root["regions/nominal"].attrs)
    assert attrs["min_depth_m"] == 0.05
    assert attrs["min_area_m2"] == 0.01
    assert attrs["gap_px"] == 3
    table = regions_table(reopened, "nominal")
    assert regions_settings(reopened, "nominal")["gap_px"] == 3
    assert [r["id"] for r in table] == [1, 2, 3]
    vols = [r["volume_m3"] for r in table]
    assert vols == sorted(vols, reverse=True)
    dth = 2 * math.pi / N_THETA
    by_z = sorted(table, key=lambda r: r["centroid_z_m"])
    hole, wrap, border = by_z
    assert hole["kind"] == "wearing"
    assert hole["n_filled"] == 300
    assert hole["area_m2"] == pytest.approx(RADIUS_M * 100 * dth * 0.5, rel=1e-9)
    assert hole["volume_m3"] == pytest.approx(0.08 * hole["area_m2"], rel=1e-6)
    assert wrap["kind"] == "scaffolding"
    assert wrap["bbox"][0] > wrap["bbox"][2]
    assert wrap["area_m2"] == pytest.approx(RADIUS_M * 80 * dth * 0.5, rel=1e-9)
    assert border["area_m2"] == pytest.approx(RADIUS_M * 100 * dth * 0.4, rel=1e-9)
    assert border["mean_depth_m"] == pytest.approx(0.06, rel=1e-6)
    # the same as labelling the whole map at once, in memory
    grid = RegionGrid(N_Z, N_THETA, Z_MIN_M, PIXEL_Z_M, dth)
    whole = regions_of_map(difference_map(), grid, RegionRule(0.05, 3, 0.01),
                           cylinder_surface().evaluate)
    assert table == whole
    json.dumps(table, allow_nan=False)            # JSON-compatible


def test_compute_regions_does_not_depend_on_bands_and_takes_a_new_depth(store):
    with Runner("sync") as runner:
        run_regions(config(store.url), store, runner)
        stored = regions_table(store, "nominal")
        for band_cols in (128, 384, N_THETA):
            assert compute_regions(store, "nominal", runner, band_cols=band_cols) == stored
        deeper = compute_regions(store, "nominal", runner, 0.075)
    assert [r["kind"] for r in deeper] == ["wearing"]
    assert deeper[0]["mean_depth_m"] == pytest.approx(0.08, rel=1e-6)
    # recomputing did not touch the stored table
    assert regions_table(store, "nominal") == stored


def test_format_csv_and_json(store):
    with Runner("sync") as runner:
        run_regions(config(store.url), store, runner)
    table = regions_table(store, "nominal")
    text = format_regions(table, "csv")
    rows = list(csv.DictReader(io.StringIO(text)))
    assert tuple(rows[0].keys()) == CSV_COLUMNS
    assert len(rows) == len(table)
    for row, reg in zip(rows, table, strict=True):
        assert int(row["id"]) == reg["id"]
        assert row["kind"] == reg["kind"]
        assert float(row["volume_m3"]) == reg["volume_m3"]      # full precision
        assert [float(row[k]) for k in ("theta_min_rad", "z_min_m", "theta_max_rad",
                                        "z_max_m")] == reg["bbox"]
    data = json.loads(format_regions(table, "json"))
    # records of the CSV's columns, bbox split
    assert [tuple(r) for r in data] == [CSV_COLUMNS] * len(table)
    assert [[r[k] for k in ("theta_min_rad", "z_min_m", "theta_max_rad", "z_max_m")]
            for r in data] == [reg["bbox"] for reg in table]
    assert [{k: v for k, v in r.items() if k in reg} for r, reg in zip(data, table, strict=True)] \
        == [{k: v for k, v in reg.items() if k != "bbox"} for reg in table]
    with pytest.raises(ValueError, match="format"):
        format_regions(table, "xml")


def test_missing_table_and_map_raise_store_errors(store):
    with pytest.raises(StoreError, match="no regions"):
        regions_table(store, "nominal")
    with Runner("sync") as runner, pytest.raises(StoreError):
        compute_regions(store, "bspline", runner)


def test_the_table_opens_in_xarray_and_pandas_along_region(store):
    xr = pytest.importorskip("xarray")
    pd = pytest.importorskip("pandas")
    from furnace_wall.storage.consolidated import consolidate
    from furnace_wall.storage.tables import REGION_COLUMNS, regions_parquet

    with Runner("sync") as runner:
        run_regions(config(store.url), store, runner)
    consolidate(store.url)
    table = regions_table(store, "nominal")
    ds = xr.open_zarr(store.url, group="regions/nominal")
    assert set(ds.sizes) == {"region"} and ds.sizes["region"] == len(table) == 3
    assert ds["area_m2"].attrs["units"] == "m2" and ds["theta_min_rad"].attrs["units"] == "rad"
    frame = ds.to_dataframe()
    assert sorted(frame.columns) == sorted(CSV_COLUMNS)   # xarray lists them by name
    frame = frame[list(CSV_COLUMNS)]
    # the attribute records, bbox split into its columns
    want = pd.DataFrame([{**{k: v for k, v in r.items() if k != "bbox"},
                          **dict(zip(("theta_min_rad", "z_min_m", "theta_max_rad", "z_max_m"),
                                     r["bbox"], strict=True))} for r in table])[list(CSV_COLUMNS)]
    pd.testing.assert_frame_equal(frame.reset_index(drop=True), want, check_dtype=False)
    records = pd.read_json(io.StringIO(format_regions(table, "json")), orient="records")
    pd.testing.assert_frame_equal(records, want, check_dtype=False)
    pytest.importorskip("pyarrow")
    parquet = pd.read_parquet(io.BytesIO(regions_parquet(table)))
    pd.testing.assert_frame_equal(parquet, want, check_dtype=False)
    assert [c.name for c in REGION_COLUMNS] == list(parquet.columns)


def test_an_empty_table_opens_with_no_rows(store, tmp_path):
    xr = pytest.importorskip("xarray")
    import zarr

    from furnace_wall.storage.tables import write_region_table

    g = zarr.open_group(str(tmp_path / "t.zarr"), mode="w")
    write_region_table(g, [])
    ds = xr.open_zarr(str(tmp_path / "t.zarr"), consolidated=False)
    assert ds.sizes["region"] == 0
    assert sorted(ds.data_vars) == sorted(CSV_COLUMNS)


def test_the_label_image_beside_the_map(store):
    import zarr

    with Runner("sync") as runner:
        run_regions(config(store.url), store, runner)
    table = regions_table(store, "nominal")
    root = zarr.open_group(store.url, mode="r")
    lab = root["maps/nominal/labels"]
    assert lab.attrs["ome"]["labels"] == ["regions"]
    meta = lab["regions"].attrs["ome"]
    assert meta["image-label"]["source"] == {"image": "../../"}
    assert {c["label-value"] for c in meta["image-label"]["colors"]} == {r["id"] for r in table}
    paths = [d["path"] for d in meta["multiscales"][0]["datasets"]]
    level0 = np.asarray(lab["regions"][paths[0]][:])
    for r in table:
        assert int((level0 == r["id"]).sum()) == r["n_pixels"] + r["n_filled"]
    for lv, path in enumerate(paths):
        np.testing.assert_array_equal(lab["regions"][path][:], level0[::2**lv, ::2**lv])
    v05 = pytest.importorskip("ome_zarr_models.v05")
    # the label image alone (ome-zarr-models looks up a labels level as a direct member, not
    # at a nested path such as the map's own "0/difference")
    v05.ImageLabel.from_zarr(lab["regions"])


def test_geojson_outlines_are_the_labelled_footprints(store):
    from furnace_wall.pipeline.outlines import regions_geojson

    with Runner("sync") as runner:
        run_regions(config(store.url), store, runner)
    table = regions_table(store, "nominal")
    doc = json.loads(json.dumps(regions_geojson(store, "nominal", table), allow_nan=False))
    assert doc["type"] == "FeatureCollection" and len(doc["features"]) == len(table)
    dth = 2 * math.pi / N_THETA

    def ring_area(ring):  # noqa: ANN001, ANN202
        return 0.5 * sum(x0 * y1 - x1 * y0 for (x0, y0), (x1, y1) in zip(ring[:-1], ring[1:],
                                                                          strict=True))

    for f, r in zip(doc["features"], table, strict=True):
        assert f["properties"]["id"] == r["id"] and f["properties"]["kind"] == r["kind"]
        polys = ([f["geometry"]["coordinates"]] if f["geometry"]["type"] == "Polygon"
                 else f["geometry"]["coordinates"])
        area = sum(ring_area(ring) for poly in polys for ring in poly)
        # the footprint's pixels, in radians x metres
        assert area == pytest.approx((r["n_pixels"] + r["n_filled"]) * dth * PIXEL_Z_M,
                                     rel=1e-9)
        xs = [x for poly in polys for ring in poly for x, _y in ring]
        ys = [y for poly in polys for ring in poly for _x, y in ring]
        t0, z0, t1, z1 = r["bbox"]
        assert min(ys) == pytest.approx(z0) and max(ys) == pytest.approx(z1)
        assert min(xs) == pytest.approx(t0)
        # a region across theta = 0 is unrolled past 2 pi
        assert max(xs) == pytest.approx(t1 if t1 > t0 else t1 + 2 * math.pi)


def test_regions_are_of_the_measured_pixels_only(store):
    # pixels of the map filled between the points (point_count 0) are not observations
    filled = difference_map()
    filled[70:80, 230:260] = 0.0                  # the hole, filled with healthy-looking wall
    for c in range(0, N_THETA, CHUNK):
        maps.write_block(store, "nominal", 0, 0, c, filled[0:CHUNK, c:c + CHUNK])
    np.testing.assert_array_equal(read_band(store, "nominal", 0, 1300, 0, N_THETA),
                                  difference_map())
    with Runner("sync") as runner:
        table = compute_regions(store, "nominal", runner)
    assert next(r for r in table if r["centroid_z_m"] < 2.0)["n_filled"] == 300


def test_a_region_wider_than_the_label_window_gets_no_ids(store, monkeypatch):
    import zarr

    from furnace_wall.pipeline.outlines import regions_geojson
    from furnace_wall.pipeline.stages import labels as labels_stage

    monkeypatch.setattr(labels_stage, "WINDOW_PIXELS", 1)     # no reach past a band
    with Runner("sync") as runner:
        info = run_regions(config(store.url), store, runner)
    table = regions_table(store, "nominal")
    ids = np.asarray(zarr.open_group(store.url, mode="r")["maps/nominal/labels/regions/0/"
                                                          "region_id"][:])
    bands = plan_regions(store, "nominal").bands
    edges = {c for band in bands for c in band}
    for r in table:
        c0 = round(r["bbox"][0] / (2 * math.pi / N_THETA))
        c1 = round(r["bbox"][2] / (2 * math.pi / N_THETA))
        # inside one band, off its edge columns, not across theta = 0
        inside = c0 < c1 and any(a < c0 and c1 < b for a, b in bands) and not edges & {c0, c1}
        assert int((ids == r["id"]).sum()) == (r["n_pixels"] + r["n_filled"] if inside else 0)
    assert info["labelled_pixels_nominal"] == int((ids > 0).sum()) > 0
    doc = regions_geojson(store, "nominal", table)
    assert [f["geometry"] is None for f in doc["features"]] == \
        [int((ids == r["id"]).sum()) == 0 for r in table]
