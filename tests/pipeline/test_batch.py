"""`furnace batch`: many furnaces on one cluster, a bad one fails alone."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from furnace_wall.pipeline.batch import load_manifest
from furnace_wall.pipeline.simulate import write_simulation
from furnace_wall.storage.errors import JobError


def test_one_bad_furnace_fails_alone(tmp_path):
    good = write_simulation(tmp_path / "bf1", preset="paper-small", seed=1, points=40_000)
    bad = tmp_path / "bf2"
    (bad / "scans").mkdir(parents=True)
    (bad / "scans" / "s.ptx").write_text("2\n2\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n1 0 0 0\n")
    (bad / "job.toml").write_text('[job]\nscans = ["scans/s.ptx"]\nstore = "bf2.zarr"\n')
    manifest = tmp_path / "manifest.toml"
    manifest.write_text('[batch]\nsummary = "summary.json"\n\n[[furnace]]\njob = "bf1/job.toml"\n'
                        '\n[[furnace]]\njob = "bf2/job.toml"\n')
    env = {**os.environ, "FURNACE_NO_PROGRESS": "1"}
    res = subprocess.run([sys.executable, "-m", "furnace_wall.pipeline.cli", "batch", str(manifest),
                          "--scheduler", "threads"], capture_output=True, text=True, env=env,
                         timeout=600)
    assert res.returncode == 1, res.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    by_name = {f["name"]: f for f in summary["furnaces"]}
    assert by_name["bf1"]["status"] == "ok"
    assert by_name["bf1"]["points"] == good.points
    assert by_name["bf2"]["status"] == "failed"
    assert "s.ptx" in by_name["bf2"]["error"] and "header" in by_name["bf2"]["error"].lower()
    assert summary["ok"] is False
    assert (good.out / "paper-small-seed1.zarr" / "zarr.json").exists()
    assert not (bad / "bf2.zarr").exists()
    assert "bf1" in res.stdout and "failed" in res.stdout


def test_manifest_errors_name_the_file(tmp_path):
    m = tmp_path / "m.toml"
    m.write_text("[batch]\n")
    with pytest.raises(JobError, match="no \\[\\[furnace\\]\\] entries"):
        load_manifest(str(m))
    m.write_text('[[furnace]]\njob = "a/job.toml"\nname = "x"\n[[furnace]]\njob = "b/job.toml"\nname = "x"\n')
    with pytest.raises(JobError, match="used twice"):
        load_manifest(str(m))
