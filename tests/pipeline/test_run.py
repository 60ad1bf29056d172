"""The whole job on a simulated furnace: store contents against the simulator's truth."""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest

from furnace_wall.pipeline.config import load_job
from furnace_wall.pipeline.job import run_job
from furnace_wall.pipeline.runner import Runner
from furnace_wall.pipeline.simulate import write_simulation
from furnace_wall.storage import maps
from furnace_wall.storage.store import FurnaceStore
from furnace_wall.tasks.frame import AxisFrame

# the whole job on a 1.2 M point furnace, shared by every test here
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def furnace_job(tmp_path_factory):
    out = tmp_path_factory.mktemp("furnace")
    files = write_simulation(out, preset="furnace", seed=3, scale=0.5, points=1_200_000)
    cfg = load_job(str(files.job), env={})
    cfg = cfg.replace(ingest=cfg.ingest.__class__(chunk_points=150_000),
                      methods=("nominal", "robust"))
    with Runner("threads") as runner:
        summary = run_job(cfg, runner)
    return files, cfg, summary


def test_every_stage_is_recorded_complete(furnace_job):
    _files, cfg, summary = furnace_job
    store = FurnaceStore.open(cfg.store)
    assert set(store.stages()) == {"ingest", "sections", "fit", "raster", "regions"}
    assert summary.stats["scans"] == 12
    assert summary.stats["points"] + summary.stats["missing"] == summary.stats["grid_points"]


def test_points_are_the_scans_in_world_coordinates(furnace_job):
    files, cfg, _ = furnace_job
    truth = json.loads(files.truth.read_text())
    store = FurnaceStore.open(cfg.store)
    frame = AxisFrame.from_dict(truth["axis"])
    xyz = store.points.read_xyz(0, 0, store.points.shape(0)[0]).reshape(-1, 3)
    xyz = xyz[np.isfinite(xyz[:, 0])]
    _t, z, r = frame.to_cylindrical(xyz)
    # most returns of a scan are on the wall (inner structures and the floor are the rest)
    top = max(s["z_max"] for s in truth["segments"])
    bottom = min(s["z_min"] for s in truth["segments"])
    on_wall = (r > 2.0) & (z > bottom + 0.05) & (z < top)
    assert on_wall.mean() > 0.6


def test_points_are_stored_as_float32_offsets_within_2_um_of_the_text(furnace_job):
    from furnace_wall.storage.encoding import registration_origin
    from furnace_wall.storage.ptx import index_ptx, read_scan

    files, cfg, _ = furnace_job
    store = FurnaceStore.open(cfg.store)
    header = index_ptx(cfg.scans[0], 1)[0]
    parsed = read_scan(header).xyz
    origin = store.points.origin(0)
    assert origin == registration_origin(header.matrix_array())
    raw = store.points.group(0)["xyz"]
    assert raw.dtype == np.float32
    back = store.points.read_xyz(0, 0, store.points.shape(0)[0])
    assert back.dtype == np.float64 and back.shape == parsed.shape
    np.testing.assert_array_equal(np.isnan(back), np.isnan(parsed))
    ok = np.isfinite(parsed)
    assert ok.mean() > 0.5
    err = np.abs(back[ok] - parsed[ok])
    assert err.max() <= 2e-6
    # the offsets are what float32 makes of the parsed points, no coarser
    np.testing.assert_array_equal(np.asarray(raw[:])[ok],
                                  (parsed - np.asarray(origin))[ok].astype(np.float32))


def test_sections_are_csr_by_plane(furnace_job):
    _files, cfg, _ = furnace_job
    store = FurnaceStore.open(cfg.store)
    lay = store.sections.layout()
    xyz, plane, scan = store.sections.read(0, lay.n_points)
    assert lay.n_points > 10_000
    assert np.all(np.diff(plane) >= 0)
    for i in (0, lay.n_planes // 2, lay.n_planes - 1):
        a, b = lay.offsets[i], lay.offsets[i + 1]
        assert np.all(plane[a:b] == i)
        # every section point lies on its plane
        np.testing.assert_allclose(xyz[a:b, 2], lay.plane_z()[i], atol=1e-9)
    assert set(np.unique(scan)) <= set(range(12))


def test_axis_and_segments_match_the_truth(furnace_job):
    files, cfg, _ = furnace_job
    truth = json.loads(files.truth.read_text())
    store = FurnaceStore.open(cfg.store)
    axis = store.attrs["axis"]
    d_fit = np.asarray(axis["direction"])
    d_true = np.asarray(truth["axis"]["direction"])
    assert math.degrees(math.acos(min(1.0, float(d_fit @ d_true)))) < 0.05
    # the fitted line passes within 1 cm of the true axis at the furnace's mid height
    z_mid = np.mean([s["z_min"] for s in truth["segments"]] + [truth["segments"][-1]["z_max"]])
    true_frame = AxisFrame.from_dict(truth["axis"])
    foot = true_frame.to_world(0.0, z_mid, 0.0)
    _t, _z, r = AxisFrame.from_dict(axis).to_cylindrical(foot)
    assert float(r) < 0.01
    types = [s["type"] for s in store.attrs["segments"]]
    assert types == [s["type"] for s in truth["segments"]]
    fitted_frame = AxisFrame.from_dict(axis)
    for got, want in zip(store.attrs["segments"][1:], truth["segments"][1:], strict=True):
        # the border's height in the true frame, through the world point on the fitted axis
        _t, z_true, _r = true_frame.to_cylindrical(fitted_frame.to_world(0.0, got["z_min"], 0.0))
        assert abs(float(z_true) - want["z_min"]) < 0.10


def test_map_opens_with_xarray_and_covers_the_wall(furnace_job):
    xr = pytest.importorskip("xarray")
    _files, cfg, _ = furnace_job
    ds = xr.open_zarr(cfg.store, group="maps/nominal/0", consolidated=False)
    d = ds["difference"]
    assert d.dims == ("z", "theta")
    assert d.dtype == np.float32
    assert float(ds["theta"][0]) > 0 and float(ds["theta"][-1]) < 2 * np.pi
    values = d.values
    store = FurnaceStore.open(cfg.store)
    mapped = store.stages()["raster"]["points_mapped_nominal"]
    # about one point a pixel where points are dense; sparse high up, many a pixel near scanners
    assert np.isfinite(values).sum() > 0.25 * mapped
    assert np.isfinite(values).mean() > 0.2
    levels = maps.map_levels(store, "nominal")
    assert levels[-1].n_z <= 256 and levels[-1].n_theta <= 256
    # pixel size from the point spacing stays under 1 cm
    assert levels[0].pixel_z_m < 0.01


def test_pyramid_levels_are_nan_aware_means(furnace_job):
    _files, cfg, _ = furnace_job
    store = FurnaceStore.open(cfg.store)
    l0 = maps.read_block(store, "nominal", 0, slice(0, 64), slice(0, 64)).astype(np.float64)
    l1 = maps.read_block(store, "nominal", 1, slice(0, 32), slice(0, 32))
    blocks = l0.reshape(32, 2, 32, 2).transpose(0, 2, 1, 3).reshape(32, 32, 4)
    # numpy warns of the cells with no value; a filled map may have none
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        expect = np.nanmean(blocks, axis=2)
    np.testing.assert_allclose(l1, expect, rtol=1e-5, atol=1e-7, equal_nan=True)


def test_rerun_resumes_and_changed_parameters_are_refused(furnace_job):
    from furnace_wall.storage.errors import StoreError

    _files, cfg, _ = furnace_job
    with Runner("sync") as runner:
        again = run_job(cfg, runner)
    assert again.skipped == ["ingest", "sections", "fit", "raster", "regions"]
    changed = cfg.replace(sections=cfg.sections.__class__(interval_m=0.1))
    with Runner("sync") as runner, pytest.raises(StoreError, match="another job"):
        run_job(changed, runner)


def test_a_store_of_an_older_format_is_not_resumed(furnace_job, tmp_path):
    import shutil

    from furnace_wall.storage.errors import StoreError

    _files, cfg, _ = furnace_job
    old = cfg.replace(store=str(tmp_path / "old.zarr"))
    shutil.copytree(cfg.store, old.store)
    store = FurnaceStore.open(old.store, mode="r+")
    store.set_attrs(format_version=1)  # float64 world points, read as offsets they'd be wrong
    with Runner("sync") as runner, pytest.raises(StoreError, match="format 1.*--force"):
        run_job(old, runner)


def test_evaluate_scores_patches_and_regions_against_the_truth(furnace_job):
    """``furnace evaluate --json``: the robust reference finds every patch and its regions
    measure the truth's area and volume past the repair depth; nominal sees the distortion."""
    import subprocess
    import sys

    files, cfg, _ = furnace_job
    out = subprocess.run([sys.executable, "-m", "furnace_wall.pipeline.cli", "evaluate", cfg.store, "--truth",
                          str(files.truth), "--json"], capture_output=True, text=True, check=True)
    scores = json.loads(out.stdout)["methods"]
    truth = json.loads(files.truth.read_text())
    assert set(scores) == {"nominal", "robust"}
    robust, nominal = scores["robust"], scores["nominal"]
    assert robust["verdict"] == robust["paper_verdict"] == "Detected"
    assert robust["found"] == robust["patches"] == len(truth["patches"])
    assert robust["depth_error_m"] < 0.003
    # no false red where the points thin out at the top (the paper's Fig. 9 failure)
    assert robust["false_red_top"] < 0.005
    assert 0.0 <= nominal["false_red_below"] <= 1.0
    # the as-built distortion reads as deterioration on the nominal surfaces (paper Fig. 7)
    assert nominal["false_alarm"] > 10 * robust["false_alarm"]
    reg = robust["regions"]
    past = [p for p in truth["patches"] if p["depth_m"] >= reg["min_depth_m"]]
    assert reg["min_depth_m"] == 0.05 and reg["patches_past_depth"] == len(past) > 0
    assert reg["matched"] == len(past)
    for row in reg["per_patch"]:
        rec = next(p for p in truth["patches"] if p["id"] == row["id"])
        assert row["true_area_m2"] == pytest.approx(rec["area_past_repair_m2"], abs=1e-4)
        assert row["kind"] == rec["kind"]
    assert reg["area_error_median"] < 0.05
    assert reg["volume_error_median"] < 0.05
