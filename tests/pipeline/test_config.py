"""Job files: defaults, relative paths, overrides and clear errors."""

from __future__ import annotations

import pytest

from furnace_wall.pipeline.config import job_toml, load_job
from furnace_wall.storage.errors import JobError


def write(tmp_path, text):
    p = tmp_path / "job.toml"
    p.write_text(text)
    return p


def test_defaults_are_the_papers(tmp_path):
    cfg = load_job(str(write(tmp_path, '[job]\nscans = ["a.ptx"]\n')), env={})
    assert cfg.sections.interval_m == 0.05
    assert cfg.circles.band_m == 0.10
    assert cfg.raster.threshold_m == 0.3
    assert cfg.regions.min_depth_m == 0.05
    assert cfg.methods == ("nominal",)
    assert cfg.scans == (str(tmp_path / "a.ptx"),)


def test_round_trip_through_job_toml(tmp_path):
    text = job_toml({"name": "f", "scans": ["s/x.ptx", "s3://bucket/y.ptx"], "store": "f.zarr",
                     "methods": ["nominal", "bspline"]}, {"sections": {"interval_m": 0.1}})
    cfg = load_job(str(write(tmp_path, text)), env={})
    assert cfg.scans == (str(tmp_path / "s/x.ptx"), "s3://bucket/y.ptx")
    assert cfg.store == str(tmp_path / "f.zarr")
    assert cfg.methods == ("nominal", "bspline")
    assert cfg.sections.interval_m == 0.1


def test_environment_overrides_the_file(tmp_path):
    p = write(tmp_path, '[job]\nscans = ["a.ptx"]\n[raster]\npixel_m = 0.008\n')
    cfg = load_job(str(p), env={"FURNACE_RASTER__PIXEL_M": "0.005"})
    assert cfg.raster.pixel_m == 0.005


@pytest.mark.parametrize(("text", "fragment"), [
    ('[job]\nscans = []\n', "scans must be a non-empty list"),
    ('[job]\nscans = ["a.ptx"]\nmethods = ["magic"]\n', "unknown method"),
    ('[job]\nscans = ["a.ptx"]\n[sections]\ninterval_m = "wide"\n', "not a number"),
    ('[job]\nscans = ["a.ptx"]\n[sections]\nintervl_m = 0.1\n', "unknown key 'intervl_m'"),
    ('[job]\nscans = ["a.ptx"]\n[sections]\ninterval_m = -1\n', "interval_m must be > 0"),
    ('[job]\nscans = ["a.ptx"]\n[sectons]\n', "unknown table"),
    ('[job\nscans', "not valid TOML"),
])
def test_bad_job_files_name_the_file_and_the_problem(tmp_path, text, fragment):
    p = write(tmp_path, text)
    with pytest.raises(JobError) as info:
        load_job(str(p), env={})
    assert str(p) in str(info.value)
    assert fragment in str(info.value)
