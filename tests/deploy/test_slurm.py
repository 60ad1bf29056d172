"""The Slurm recipe (deploy/slurm/furnace_batch.py) on a real one-node Slurm: workers are Slurm
jobs under ``adapt``; a batch finishes with the maps of a local run, bit for bit, also when a
worker's job is cancelled mid-batch and when workers retire before their wall time."""

from __future__ import annotations

import dataclasses
import json
import re
import subprocess
import sys
import time
from datetime import datetime
from pathlib import Path

import pytest

from tests.deploy.conftest import (
    DEPLOY,
    assert_same_maps,
    load_recipe,
    stages_of,
    store_maps,
    write_manifest,
)

RECIPE = DEPLOY / "slurm" / "furnace_batch.py"
ALL_STAGES = {"ingest", "sections", "fit", "raster", "regions"}
#: the longest a batch of the three small furnaces may take on a loaded two-core machine
BATCH_TIMEOUT_S = 400
#: a whole batch on Slurm workers: tens of seconds, minutes on a loaded machine
def cluster_test(fn):
    return pytest.mark.slow(pytest.mark.timeout(1200)(fn))



@pytest.fixture(scope="module")
def recipe():
    return load_recipe("slurm/furnace_batch.py", "furnace_batch")


# ---------------------------------------------------------------- the recipe's own rules
@pytest.mark.parametrize(("text", "seconds"), [
    ("02:00:00", 7200), ("90", 5400), ("01:30", 90), ("1-00", 86400), ("1-02:03:04", 93784),
    ("10m", 600), ("90s", 90), ("1.5h", 5400),
])
def test_slurm_times_parse_as_slurm_reads_them(recipe, text, seconds):
    assert recipe.parse_duration_s(text) == seconds


@pytest.mark.parametrize("text", ["", "ab", "1:2:3:4", "x-01", "5q"])
def test_a_bad_time_is_refused(recipe, text):
    with pytest.raises(recipe.RecipeError, match="not a Slurm time"):
        recipe.parse_duration_s(text)


def test_lifetime_is_the_walltime_less_the_margin_and_never_restarts(recipe):
    args = recipe.worker_lifetime_args("04:00:00", "10m", "4m")
    assert args == ["--lifetime", f"{4 * 3600 - 600}s", "--lifetime-stagger", "240s"]
    assert "--lifetime-restart" not in RECIPE.read_text().split('"""', 2)[2]


@pytest.mark.parametrize(("wall", "margin", "stagger", "match"), [
    ("00:05:00", "5m", "1m", "leaves no lifetime"),
    ("01:00:00", "5m", "5m", "at most --lifetime-margin"),    # the latest leaver meets the wall time
    ("00:01:00", "50s", "46s", "at most --lifetime-margin"),   # no room for the handover
])
def test_a_stagger_past_the_margin_is_refused(recipe, wall, margin, stagger, match):
    with pytest.raises(recipe.RecipeError, match=match):
        recipe.worker_lifetime_args(wall, margin, stagger)


def test_bad_options_exit_2_with_one_line(tmp_path):
    res = subprocess.run([sys.executable, str(RECIPE), str(tmp_path / "none.toml"), "--walltime", "00:05:00",
                          "--lifetime-margin", "10m"], capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
    assert res.stderr.count("\n") == 1 and res.stderr.startswith("error: furnace_batch.py: ")
    assert "Traceback" not in res.stderr


# ---------------------------------------------------------------- a real Slurm
def recipe_command(manifest: Path, logs: Path, *extra: str) -> list[str]:
    """The recipe as an operator runs it, every address on loopback, two 1-core worker jobs."""
    return [sys.executable, str(RECIPE), str(manifest), "--interface", "lo", "--min-workers", "2",
            "--max-workers", "2", "--memory", "1GiB", "--log-directory", str(logs), *extra]


def worker_logs(logs: Path) -> dict[int, str]:
    """Slurm job id -> the worker job's stderr (dask-jobqueue names them NAME-JOBID.err)."""
    found = {}
    for p in logs.glob("*.err"):
        m = re.search(r"-(\d+)\.err$", p.name)
        if m:
            found[int(m.group(1))] = p.read_text(errors="replace")
    return found


def log_times(text: str, needle: str) -> list[datetime]:
    """When the lines of a worker log that contain ``needle`` were written."""
    return [datetime.strptime(line[:23], "%Y-%m-%d %H:%M:%S,%f") for line in text.splitlines()
            if needle in line and re.match(r"\d{4}-\d\d-\d\d ", line)]


def assert_batch_ok(folder: Path, furnaces, local_maps) -> None:
    """The summary says every furnace finished; each store has every stage and the local map
    of its furnace (a furnace listed again under another name has its scans' map)."""
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["ok"], summary
    assert [r["name"] for r in summary["furnaces"]] == [f.name for f in furnaces]
    for f in furnaces:
        store = folder / "stores" / f"{f.name}.zarr"
        assert ALL_STAGES <= set(stages_of(store)), f.name
        assert_same_maps(store_maps(str(store)), local_maps[f.folder.name])


@cluster_test
def test_a_batch_on_slurm_workers_gives_the_local_maps(slurm, slurm_env, furnaces, local_maps, tmp_path):
    manifest = write_manifest(tmp_path, furnaces)
    res = subprocess.run(recipe_command(manifest, tmp_path / "logs", "--walltime", "00:30:00"),
                         env=slurm_env, capture_output=True, text=True, timeout=BATCH_TIMEOUT_S)
    assert res.returncode == 0, res.stderr[-3000:]
    assert_batch_ok(tmp_path, furnaces, local_maps)
    logs = worker_logs(tmp_path / "logs")
    assert len(logs) >= 2, "the workers did not run as Slurm jobs"
    assert all("Registered to:" in t for t in logs.values())


@cluster_test
def test_a_worker_job_cancelled_mid_batch(slurm, slurm_env, furnaces, local_maps, tmp_path):
    manifest = write_manifest(tmp_path, furnaces)
    stores = [tmp_path / "stores" / f"{f.name}.zarr" for f in furnaces]
    proc = subprocess.Popen(recipe_command(manifest, tmp_path / "logs", "--walltime", "00:30:00"),
                            env=slurm_env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    cancelled, at_cancel, summary_before = None, None, None
    try:
        deadline = time.monotonic() + BATCH_TIMEOUT_S
        while time.monotonic() < deadline and proc.poll() is None and cancelled is None:
            # mid-batch: a furnace has finished its ingest, no furnace has finished every stage
            states = [set(stages_of(s)) for s in stores]
            running = [j for j, name, state in slurm.jobs() if name == "furnace-worker" and state == "RUNNING"]
            if any("ingest" in s for s in states) and running:
                slurm.run("scancel", running[0])
                cancelled, at_cancel = int(running[0]), states
                summary_before = (tmp_path / "summary.json").exists()
            time.sleep(0.2)
        _, err = proc.communicate(timeout=BATCH_TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert cancelled is not None, "no worker job was running after the first ingest"
    assert not all(ALL_STAGES <= s for s in at_cancel), "the batch had finished before the cancel"
    assert not summary_before, "the batch had written its summary before the cancel"
    assert proc.returncode == 0, err[-3000:]
    assert_batch_ok(tmp_path, furnaces, local_maps)
    logs = worker_logs(tmp_path / "logs")
    # the cancelled job was a worker of this batch, and Slurm ended it, not the recipe
    assert "Registered to:" in logs[cancelled] and "CANCELLED" in logs[cancelled]
    assert "worker-lifetime-reached" not in logs[cancelled]


@cluster_test
def test_workers_retire_before_their_walltime_mid_batch(slurm, slurm_env, furnaces, local_maps, tmp_path):
    # a one-minute wall time, workers retiring 15 s +- 2 s after they start, so that workers
    # leave mid-batch: the furnaces one at a time, each five times (15 stores), keep the batch
    # longer than a worker's life on an idle machine (nine stores took 13.5 s there). A worker's
    # life must stay well above its longest task (a task on a retiring worker starts again
    # elsewhere): 8 s on a loaded machine never got past a fit, and at 12 s the workers spent
    # most of their lives starting.
    batch = [*furnaces, *(dataclasses.replace(f, name=f"{f.name}-{k}") for k in range(2, 6)
                          for f in furnaces)]
    manifest = write_manifest(tmp_path, batch, concurrency=1)
    # Dask waits 15 s before it gives up a gone worker and adapt replaces its job; a test of a
    # one-minute wall time waits 3 s (workers that retire are not coming back)
    env = {**slurm_env, "DASK_DISTRIBUTED__DEPLOY__LOST_WORKER_TIMEOUT": "3s"}
    res = subprocess.run(recipe_command(manifest, tmp_path / "logs", "--walltime", "00:01:00",
                                        "--lifetime-margin", "45s", "--lifetime-stagger", "2s"),
                         env=env, capture_output=True, text=True, timeout=2 * BATCH_TIMEOUT_S)
    assert res.returncode == 0, res.stderr[-3000:]
    assert_batch_ok(tmp_path, batch, local_maps)
    # no torn chunk: every chunk decoded above; no write was left half-done
    for f in batch:
        assert not list((tmp_path / "stores" / f"{f.name}.zarr").rglob("*.partial"))
    logs = worker_logs(tmp_path / "logs")
    retired = {j: log_times(t, "Reason: worker-lifetime-reached") for j, t in logs.items()}
    retired = {j: ts for j, ts in retired.items() if ts}
    summary_at = datetime.fromtimestamp((tmp_path / "summary.json").stat().st_mtime)
    assert retired, "no worker retired"
    assert min(min(ts) for ts in retired.values()) < summary_at, "no worker retired mid-batch"
    assert not any("DUE TO TIME LIMIT" in t for t in logs.values()), "Slurm killed a worker at its wall time"
    assert len(logs) > 2, "adapt started no replacement worker"


@cluster_test
def test_the_sbatch_script_runs_the_batch_as_a_slurm_job(slurm, slurm_env, furnaces, local_maps, tmp_path):
    # the driver takes one of the node's two cores, so one worker job at a time
    manifest = write_manifest(tmp_path, furnaces)
    env = {**slurm_env, "MIN_WORKERS": "1", "MAX_WORKERS": "1", "FURNACE_INTERFACE": "lo",
           "WORKER_WALLTIME": "00:30:00", "WORKER_LOG_DIRECTORY": str(tmp_path / "logs")}
    log = tmp_path / "driver-%j.log"
    res = subprocess.run(["sbatch", "--wait", f"--output={log}", str(DEPLOY / "slurm" / "furnace.sbatch"),
                          str(manifest)], env=env, cwd=DEPLOY.parent, capture_output=True, text=True,
                         timeout=BATCH_TIMEOUT_S)
    driver_log = "".join(p.read_text(errors="replace") for p in tmp_path.glob("driver-*.log"))
    assert res.returncode == 0, res.stderr + driver_log[-3000:]
    assert_batch_ok(tmp_path, furnaces, local_maps)
    assert "summary:" in driver_log and len(worker_logs(tmp_path / "logs")) >= 1
