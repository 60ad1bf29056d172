"""What a dashboard author does with a furnace store, with xarray, pandas, zarr and
ome-zarr-models only: no import of this project (docs/reading-the-store.md shows these calls).

The store is made by the ``furnace`` command line, as a plant would make it.
"""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

xr = pytest.importorskip("xarray")
pd = pytest.importorskip("pandas")
zarr = pytest.importorskip("zarr")

# a whole job and several runs of the command line
pytestmark = pytest.mark.slow

ENV = {**os.environ, "FURNACE_NO_PROGRESS": "1"}
REPO = Path(__file__).resolve().parents[1]


def furnace(*args: str) -> subprocess.CompletedProcess[bytes]:
    res = subprocess.run([sys.executable, "-m", "furnace_wall.pipeline.cli", *args], env=ENV,
                         capture_output=True, timeout=600)
    assert res.returncode == 0, res.stderr.decode()
    return res


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> str:
    out = tmp_path_factory.mktemp("plant")
    furnace("simulate", str(out / "sim"), "--preset", "paper-small", "--seed", "5",
            "--points", "40000")
    url = str(out / "bf.zarr")
    furnace("run", str(out / "sim" / "job.toml"), "--out", url, "--methods", "nominal,robust",
            "--scheduler", "sync")
    return url


def test_a_map_level_opens_in_xarray(store):
    # pytest turns warnings into errors: the open must not warn (consolidated metadata)
    ds = xr.open_zarr(store, group="maps/robust/0")
    d = ds["difference"]
    assert d.dims == ("z", "theta") and d.attrs["units"] == "m"
    assert ds["z"].attrs["units"] == "m" and ds["theta"].attrs["units"] == "rad"
    count = ds["point_count"]
    measured = count > 0
    # filled between the sparse points: far more pixels with a value than with a point
    assert float(d.notnull().mean()) > 0.99 > 0.2 > float(measured.mean())
    assert bool(d.where(measured).notnull().sum() == measured.sum())
    near = d.sel(theta=1.0, z=5.0, method="nearest")
    assert np.isfinite(float(near))


def test_the_whole_store_opens_as_a_datatree(store):
    tree = xr.open_datatree(store, engine="zarr")
    levels = sorted(tree["maps"]["nominal"].children, key=int)
    assert levels[0] == "0" and len(levels) >= 2
    for level in levels:
        ds = tree["maps"]["nominal"][level].to_dataset()
        assert ds["difference"].dims == ("z", "theta")
    fine, coarse = (tree["maps"]["nominal"][lv].to_dataset() for lv in (levels[0], levels[1]))
    assert coarse.sizes["theta"] == -(-fine.sizes["theta"] // 2)
    assert tree["regions"]["nominal"].to_dataset().sizes["region"] >= 1


def test_the_regions_table_in_xarray_and_pandas(store):
    table = xr.open_zarr(store, group="regions/robust").to_dataframe()
    assert table.index.name == "region"
    records = zarr.open_group(store, mode="r")["regions/robust"].attrs["regions"]
    assert sorted(table["id"]) == sorted(r["id"] for r in records)
    by_id = table.set_index("id")
    for r in records:
        row = by_id.loc[r["id"]]
        assert row["kind"] == r["kind"] and row["volume_m3"] == r["volume_m3"]
        assert [row[k] for k in ("theta_min_rad", "z_min_m", "theta_max_rad", "z_max_m")] \
            == r["bbox"]
    ds = xr.open_zarr(store, group="regions/robust")
    assert ds["volume_m3"].attrs["units"] == "m3" and ds["centroid_theta_rad"].attrs["units"] \
        == "rad"


@pytest.mark.parametrize("fmt", ["csv", "json", "parquet"])
def test_furnace_regions_output_reads_in_pandas(store, fmt):
    if fmt == "parquet":
        pytest.importorskip("pyarrow")
    data = furnace("regions", store, "--method", "robust", "--format", fmt).stdout
    frame = {"csv": lambda b: pd.read_csv(io.BytesIO(b)),
             "json": lambda b: pd.read_json(io.BytesIO(b), orient="records"),
             "parquet": lambda b: pd.read_parquet(io.BytesIO(b))}[fmt](data)
    want = xr.open_zarr(store, group="regions/robust").to_dataframe().reset_index(drop=True)
    pd.testing.assert_frame_equal(frame[list(want.columns)], want, check_dtype=False)


def test_the_map_is_an_ome_zarr_image(store):
    v05 = pytest.importorskip("ome_zarr_models.v05")
    image = v05.Image.from_zarr(zarr.open_group(f"{store}/maps/robust", mode="r"))
    paths = [d.path for d in image.ome_attributes.multiscales[0].datasets]
    assert paths[0] == "0/difference"


def test_a_resumed_run_keeps_the_consolidated_metadata_true(store):
    furnace("run", str(Path(store).parent / "sim" / "job.toml"), "--out", store, "--methods",
            "nominal,robust", "--scheduler", "sync")
    seen = zarr.open_group(store, mode="r", use_consolidated=True)
    real = zarr.open_group(store, mode="r", use_consolidated=False)
    assert dict(seen.attrs) == dict(real.attrs)
    assert json.loads((Path(store) / "zarr.json").read_text())["consolidated_metadata"]

    def nodes(g):  # noqa: ANN001, ANN202
        return sorted(name for name, _ in g.members(max_depth=None))

    with pytest.warns(UserWarning, match="not recognized"):  # the quicklook folder
        walked = nodes(real)
    assert nodes(seen) == walked
    xr.open_zarr(store, group="maps/nominal/0")


def test_the_dashboard_example_runs(store, tmp_path):
    pytest.importorskip("matplotlib")
    png = tmp_path / "wall.png"
    res = subprocess.run([sys.executable, str(REPO / "examples" / "dashboard.py"), store,
                          "--method", "robust", "--out", str(png)], env=ENV,
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    records = zarr.open_group(store, mode="r")["regions/robust"].attrs["regions"]
    deepest = sorted(records, key=lambda r: -r["max_depth_m"])[:5]
    listed = [int(line.split()[0]) for line in res.stdout.splitlines()[1:]]
    assert listed == [r["id"] for r in deepest]
