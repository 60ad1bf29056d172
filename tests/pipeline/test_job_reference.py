"""docs/job-file.md is what the generator writes from pipeline/config.py, and covers every key."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

from furnace_wall.pipeline import config

DOC = Path(__file__).resolve().parents[2] / "docs" / "job-file.md"


def test_committed_reference_is_what_the_generator_writes():
    res = subprocess.run([sys.executable, "-m", "furnace_wall.pipeline.config", "--reference"],
                         capture_output=True, text=True, check=True)
    assert DOC.read_text() == res.stdout, (
        "docs/job-file.md is stale: python -m furnace_wall.pipeline.config --reference "
        "> docs/job-file.md")


def test_every_key_has_a_row_with_its_default_and_override():
    text = DOC.read_text()
    job = config.JobConfig(scans=("a.ptx",), store="s.zarr")
    for tname in config._TABLES:
        section = text.split(f"## `[{tname}]`", 1)[1].split("\n## ", 1)[0]
        params = getattr(job, tname)
        for f in dataclasses.fields(params):
            row = next(ln for ln in section.splitlines() if ln.startswith(f"| `{f.name}` |"))
            value = getattr(params, f.name)
            shown = "unset" if value is None else f"`{config._toml_value(value)}`"
            assert f"| {shown} |" in row
            assert row.endswith(f"| `FURNACE_{tname.upper()}__{f.name.upper()}` |")


def test_the_documented_override_is_the_one_the_loader_reads(tmp_path):
    # the variable the reference names for each key changes that key, and only that key
    job = config.JobConfig(scans=("a.ptx",), store="s.zarr")
    for tname in config._TABLES:
        for f in dataclasses.fields(getattr(job, tname)):
            default = getattr(getattr(job, tname), f.name)
            new = 0.004 if default is None else 2 * default  # valid for every key
            env = {f"FURNACE_{tname.upper()}__{f.name.upper()}": str(new)}
            cfg = config.config_from_scans(["a.ptx"], "s.zarr", env=env)
            assert getattr(getattr(cfg, tname), f.name) == new
            assert dataclasses.replace(getattr(cfg, tname), **{f.name: default}) == getattr(job, tname)
