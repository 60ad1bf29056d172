"""The command line as a user meets it: exit codes, one-line errors, nothing half-written."""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys

import pytest

ENV = {**os.environ, "FURNACE_NO_PROGRESS": "1"}


def furnace(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "furnace_wall.pipeline.cli", *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, env=ENV, timeout=600)


def digest(folder):
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            h.update(p.name.encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def test_simulate_is_deterministic(tmp_path):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    for out, seed in ((a, 5), (b, 5), (c, 6)):
        res = furnace("simulate", out, "--preset", "paper-small", "--seed", seed,
                      "--points", 40_000)
        assert res.returncode == 0, res.stderr
    assert (a / "truth.json").exists() and (a / "job.toml").exists()
    assert list((a / "scans").glob("*.ptx"))
    assert digest(a) == digest(b)
    assert digest(a) != digest(c)


GOOD_HEADER = "3\n2\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n"
GOOD_POINTS = "".join(f"{c}.5 {r}.25 1.0 0.5\n" for c in range(3) for r in range(2))


@pytest.mark.parametrize(("text", "line", "fragment"), [
    (GOOD_HEADER + GOOD_POINTS[:-30], 15, "truncated"),  # the last (cut) line present
    (GOOD_HEADER + GOOD_POINTS.replace("1.5 0.25", "1.5 x.25", 1), 13, "not a number"),
    (GOOD_HEADER.replace("3\n", "three\n", 1) + GOOD_POINTS, 1, ""),
])
def test_bad_ptx_exits_2_with_one_line_and_leaves_no_store(tmp_path, text, line, fragment):
    bad = tmp_path / "bad.ptx"
    bad.write_text(text)
    store = tmp_path / "out.zarr"
    res = furnace("run", bad, "--out", store, "--scheduler", "sync")
    assert res.returncode == 2, res.stderr
    lines = [ln for ln in res.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith(f"error: {bad}:{line}:"), lines[0]
    if fragment:
        assert fragment in lines[0]
    assert "Traceback" not in res.stderr
    assert not store.exists()


def test_bad_ptx_on_the_local_cluster_logs_nothing_but_the_error(tmp_path):
    """On the default scheduler (a local cluster in the command's process) neither
    distributed's INFO lines nor the failing worker's traceback reach stderr."""
    bad = tmp_path / "bad.ptx"
    bad.write_text("garbage\n")
    store = tmp_path / "out.zarr"
    res = furnace("run", bad, "--out", store, "--workers", "1")
    assert res.returncode == 2, res.stderr
    lines = [ln for ln in res.stderr.strip().splitlines() if ln.strip()]
    assert lines[-1].startswith(f"error: {bad}:1:"), res.stderr
    for noise in ("INFO", "Traceback", "Compute Failed", "distributed."):
        assert noise not in res.stderr, res.stderr
    assert not store.exists()


def test_missing_file_and_bad_job_file_exit_2(tmp_path):
    res = furnace("run", tmp_path / "nope.ptx", "--out", tmp_path / "s.zarr", "--scheduler", "sync")
    assert res.returncode == 2
    assert "nope.ptx" in res.stderr and "Traceback" not in res.stderr
    job = tmp_path / "job.toml"
    job.write_text("[job]\nscans = ['a.ptx']\n[sections]\ninterval_m = 0\n")
    res = furnace("run", job, "--scheduler", "sync")
    assert res.returncode == 2
    assert f"error: {job}" in res.stderr


def test_info_on_something_that_is_not_a_store(tmp_path):
    res = furnace("info", tmp_path)
    assert res.returncode == 2
    assert "no furnace store" in res.stderr


def test_simulate_rejects_a_scale_for_the_paper_wall(tmp_path):
    res = furnace("simulate", tmp_path / "x", "--preset", "paper-small", "--scale", 2)
    assert res.returncode == 2
    assert "Traceback" not in res.stderr
    assert res.stderr.startswith("error: paper-small:") and "scale" in res.stderr
