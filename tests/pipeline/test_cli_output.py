"""What the command line prints: ``--version``, and ``-q`` (errors and one summary line only)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from importlib.metadata import version

import pytest

# progress bars left on: -q must be what turns them off
ENV = {k: v for k, v in os.environ.items() if k != "FURNACE_NO_PROGRESS"}


def furnace(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "furnace_wall.pipeline.cli", *map(str, args)],
                          cwd=cwd, capture_output=True, text=True, env=ENV, timeout=600)


def test_version_is_the_installed_distributions():
    res = furnace("--version")
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == f"furnace-wall {version('furnace-wall')}"
    assert res.stderr == ""


def test_verbose_and_quiet_exclude_each_other(tmp_path):
    res = furnace("-q", "-v", "info", tmp_path)
    assert res.returncode == 2
    assert "exclude each other" in res.stderr


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    out = tmp_path_factory.mktemp("quiet") / "sim"
    res = furnace("-q", "simulate", out, "--preset", "paper-small", "--seed", 2,
                  "--points", 40_000)
    assert res.returncode == 0, res.stderr
    return out, res


def test_quiet_simulate_prints_one_line(simulated):
    out, res = simulated
    assert res.stderr == ""
    lines = res.stdout.splitlines()
    assert len(lines) == 1, res.stdout
    # the scans on disk are what the line says
    n_files = len(list((out / "scans").glob("*.ptx")))
    assert lines[0].startswith(f"wrote {n_files} scan(s), ")


def _points_in_ptx(folder):
    """Grid points of every PTX file by reading the headers (columns x rows)."""
    total = 0
    for path in sorted(folder.glob("*.ptx")):
        with open(path) as f:
            cols, rows = int(f.readline()), int(f.readline())
        total += cols * rows
    return total


def test_quiet_run_prints_only_the_summary_line(simulated):
    out, _ = simulated
    store = out.parent / "q.zarr"
    quiet = furnace("-q", "run", out / "job.toml", "--out", store, "--scheduler", "sync")
    assert quiet.returncode == 0, quiet.stderr
    assert quiet.stderr == ""  # no progress bars, no log lines
    lines = quiet.stdout.splitlines()
    assert len(lines) == 1, quiet.stdout
    points = _points_in_ptx(out / "scans")
    assert re.fullmatch(rf"furnace store {re.escape(str(store))}: {points:,} points, "
                        r"regions nominal \d+, [0-9.]+ s", lines[0]), lines[0]
    # the same run without -q draws its progress and a table: -q is what silenced them
    loud = furnace("run", out / "job.toml", "--out", store, "--scheduler", "sync", "--force")
    assert loud.returncode == 0, loud.stderr
    assert "tasks" in loud.stderr
    assert len(loud.stdout.splitlines()) > 5


def test_quiet_bad_input_prints_the_error_alone(tmp_path):
    bad = tmp_path / "bad.ptx"
    bad.write_text("three\n2\n")
    res = furnace("-q", "run", bad, "--out", tmp_path / "out.zarr", "--scheduler", "sync")
    assert res.returncode == 2
    assert res.stdout == ""
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith(f"error: {bad}:1:"), lines[0]
