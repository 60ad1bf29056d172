"""Dask for real: the same map on every scheduler, object stores, killed jobs and workers."""

from __future__ import annotations

import dataclasses
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from distributed.diagnostics.plugin import SchedulerPlugin

from furnace_wall.pipeline.config import load_job
from furnace_wall.pipeline.job import run_job
from furnace_wall.pipeline.runner import Runner
from furnace_wall.pipeline.simulate import write_simulation
from furnace_wall.storage import maps
from furnace_wall.storage.store import FurnaceStore

ENV = {**os.environ, "FURNACE_NO_PROGRESS": "1"}


# whole jobs on local, multi-process and S3-backed clusters, some with kills
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def paper_job(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    files = write_simulation(out, preset="paper-small", seed=4, points=90_000)
    # small chunks so every stage has many tasks
    text = files.job.read_text() + "\n[ingest]\nchunk_points = 6000\n"
    files.job.write_text(text)
    return files


def the_map(url: str, method: str = "nominal") -> dict[int, np.ndarray]:
    store = FurnaceStore.open(url)
    return {lv.level: np.asarray(maps.difference_array(store, method, lv.level)[:])
            for lv in maps.map_levels(store, method)}


def assert_same_map(a: dict[int, np.ndarray], b: dict[int, np.ndarray]) -> None:
    assert a.keys() == b.keys()
    for level in a:
        np.testing.assert_array_equal(a[level], b[level], err_msg=f"level {level}")


@pytest.fixture(scope="module")
def clean_map(paper_job, tmp_path_factory):
    cfg = load_job(str(paper_job.job), env={})
    cfg = dataclasses.replace(cfg, store=str(tmp_path_factory.mktemp("clean") / "s.zarr"))
    with Runner("sync") as runner:
        run_job(cfg, runner)
    m = the_map(cfg.store)
    assert np.isfinite(m[0]).sum() > 0.8 * 90_000  # about one point a pixel
    return m


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_same_map_on_threads_and_a_local_cluster(paper_job, clean_map, tmp_path):
    cfg = load_job(str(paper_job.job), env={})
    for name, runner in (("threads", Runner("threads")), ("cluster", Runner(None, workers=2))):
        c = dataclasses.replace(cfg, store=str(tmp_path / f"{name}.zarr"))
        with runner:
            run_job(c, runner)
        assert_same_map(the_map(c.store), clean_map)


def test_same_map_on_a_multi_process_cluster(paper_job, clean_map, tmp_path):
    port = free_port()
    procs = [subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler",
                               "--host", "127.0.0.1", "--port", str(port),
                               "--dashboard-address", ":0"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        for _ in range(2):
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "distributed.cli.dask_worker", f"tcp://127.0.0.1:{port}",
                 "--nthreads", "1", "--no-dashboard"],
                env={**ENV, "NUMBA_NUM_THREADS": "1"},
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        from distributed import Client

        with Client(f"tcp://127.0.0.1:{port}", timeout=60) as c:
            c.wait_for_workers(2, timeout=120)
        store = tmp_path / "remote.zarr"
        res = subprocess.run([sys.executable, "-m", "furnace_wall.pipeline.cli", "run", str(paper_job.job),
                              "--out", str(store), "--scheduler", f"tcp://127.0.0.1:{port}"],
                             env=ENV, capture_output=True, text=True, timeout=600)
        assert res.returncode == 0, res.stderr
        assert_same_map(the_map(str(store)), clean_map)
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(timeout=30)


def test_full_job_through_s3(tmp_path):
    """A whole job reading its PTX from and writing its store to an S3 server (moto on
    loopback) gives the map of the same job on local files."""
    pytest.importorskip("s3fs")
    moto_server = pytest.importorskip("moto.server")
    server = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    env = {**ENV, "AWS_ENDPOINT_URL": f"http://{host}:{port}", "AWS_ACCESS_KEY_ID": "test",
           "AWS_SECRET_ACCESS_KEY": "test", "AWS_DEFAULT_REGION": "us-east-1"}
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        import s3fs

        files = write_simulation(tmp_path, preset="paper-small", seed=2, points=40_000)
        local = load_job(str(files.job), env={})
        with Runner("sync") as runner:
            run_job(local, runner)
        fs = s3fs.S3FileSystem()
        fs.mkdir("furnaces")
        for scan in files.scans:
            fs.put(str(scan), f"furnaces/bf/scans/{scan.name}")
        job = tmp_path / "s3-job.toml"
        job.write_text("[job]\nscans = [" + ", ".join(
            f'"s3://furnaces/bf/scans/{p.name}"' for p in files.scans)
            + ']\nstore = "s3://furnaces/bf/bf.zarr"\nseed = 2\n')
        res = subprocess.run([sys.executable, "-m", "furnace_wall.pipeline.cli", "run", str(job),
                              "--scheduler", "threads"], env=env, capture_output=True,
                             text=True, timeout=600)
        assert res.returncode == 0, res.stderr
        assert fs.exists("furnaces/bf/bf.zarr/maps/nominal/0/difference/zarr.json")
        assert_same_map(the_map("s3://furnaces/bf/bf.zarr"), the_map(local.store))
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        server.stop()


def _group_gone(pgid: int, timeout_s: float) -> bool:
    """True once no process of group ``pgid`` is left (orphans are reaped by init)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.05)
    return False


@pytest.mark.parametrize("stage", ["ingest", "sections", "raster"])
def test_killed_job_resumes_to_the_same_map(paper_job, clean_map, tmp_path, stage):
    store = tmp_path / "killed.zarr"
    cmd = [sys.executable, "-m", "furnace_wall.pipeline.cli", "run", str(paper_job.job), "--out", str(store),
           "--scheduler", "sync"]
    proc = subprocess.Popen(cmd, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    ledger = store / "_done" / stage
    deadline = time.monotonic() + 300
    killed = False
    while time.monotonic() < deadline and proc.poll() is None:
        if ledger.exists() and sum(1 for p in ledger.iterdir() if p.suffix == ".json") >= 2:
            os.killpg(proc.pid, signal.SIGKILL)
            killed = True
            break
        time.sleep(0.01)
    proc.wait(timeout=60)
    assert killed, f"the job ended before its {stage} stage could be interrupted"
    # the job died of the signal (not of its own end), with none of its processes left
    assert proc.returncode == -signal.SIGKILL
    assert _group_gone(proc.pid, timeout_s=30.0)
    stages = FurnaceStore.open(str(store)).stages()
    assert stage not in stages, "killed after the stage finished: not a mid-stage kill"
    done_at_kill = {p.name for p in ledger.iterdir() if p.suffix == ".json"}
    assert len(done_at_kill) >= 2
    res = subprocess.run(cmd, env=ENV, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    assert stage in FurnaceStore.open(str(store)).stages()  # the rerun finished the stage
    if stage != "ingest":
        assert "resumed" in res.stdout  # the finished stages were not run again
    assert_same_map(the_map(str(store)), clean_map)
    assert not (store / "_done").exists()
    assert not (store / "_staging").exists()


class StageWatch(SchedulerPlugin):
    """Counts, on the scheduler, the starts of a stage's tasks (keys beginning with one of
    ``prefixes``) and, for every worker removed, how many of them were still to run."""

    name = "stage-watch"

    def __init__(self, prefixes: tuple[str, ...]) -> None:
        self.prefixes = prefixes
        self.starts: dict[str, int] = {}
        self.removed: list[tuple[str, int]] = []

    def _ours(self, key: object) -> bool:
        return isinstance(key, str) and key.startswith(self.prefixes)

    def transition(self, key, start, finish, *args, stimulus_id=None, **kwargs) -> None:  # noqa: ANN001
        if finish == "processing" and self._ours(key):
            self.starts[key] = self.starts.get(key, 0) + 1

    def remove_worker(self, scheduler, worker, *, stimulus_id=None, **kwargs) -> None:  # noqa: ANN001
        left = sum(1 for k, ts in scheduler.tasks.items()
                   if self._ours(k) and ts.state in ("queued", "waiting", "processing", "no-worker"))
        self.removed.append((worker, left))


def _watch_report(dask_scheduler) -> tuple[dict[str, int], list[tuple[str, int]]]:  # noqa: ANN001
    watch = dask_scheduler.plugins[StageWatch.name]
    return dict(watch.starts), list(watch.removed)


def _running(dask_scheduler, prefixes: tuple[str, ...]) -> list[str]:  # noqa: ANN001
    """Workers running (or holding to run) a task whose key begins with one of ``prefixes``."""
    return sorted({ts.processing_on.address for k, ts in dask_scheduler.tasks.items()
                   if isinstance(k, str) and k.startswith(prefixes) and ts.processing_on})


# the ingest tasks also slice their chunks for the sections stage
@pytest.mark.parametrize(("stage", "prefixes"), [("ingest", ("ingest-",)),
                                                 ("raster", ("bin-", "map-"))])
def test_killed_worker_does_not_change_the_map(paper_job, clean_map, tmp_path, stage, prefixes):
    """A worker killed while it runs a task of the stage: the scheduler sees it gone with tasks
    of the stage still to run, starts some of them again, and the map is the clean run's."""
    cfg = load_job(str(paper_job.job), env={})
    cfg = dataclasses.replace(cfg, store=str(tmp_path / "w.zarr"))
    with Runner(None, workers=2) as runner:
        runner.client.register_plugin(StageWatch(prefixes))
        pids = runner.client.run(os.getpid)
        ledger = Path(cfg.store) / "_done" / stage
        killed: list[tuple[str, int]] = []

        def kill_when_the_stage_runs() -> None:
            deadline = time.monotonic() + 600
            while time.monotonic() < deadline:
                if ledger.exists() and any(p.suffix == ".json" for p in ledger.iterdir()):
                    busy = [a for a in runner.client.run_on_scheduler(_running, prefixes=prefixes)
                            if a in pids]
                    if busy:
                        os.kill(pids[busy[0]], signal.SIGKILL)
                        killed.append((busy[0], pids[busy[0]]))
                        return
                time.sleep(0.005)

        t = threading.Thread(target=kill_when_the_stage_runs, daemon=True)
        t.start()
        run_job(cfg, runner)
        t.join(timeout=5)
        starts, removed = runner.client.run_on_scheduler(_watch_report)
    assert killed, f"no worker was seen running a task of the {stage} stage: nothing was killed"
    address, pid = killed[0]
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)
    # the scheduler lost that worker while tasks of the stage were still to run ...
    assert any(w == address and left > 0 for w, left in removed), removed
    # ... and started some of them again: more starts than tasks
    assert sum(starts.values()) > len(starts), f"no task of the {stage} stage was rerun"
    assert_same_map(the_map(cfg.store), clean_map)


def test_data_error_on_a_cluster_names_stage_scan_and_chunk(paper_job, tmp_path):
    scan = paper_job.scans[0]
    lines = scan.read_text().splitlines(keepends=True)
    bad_line = 10 + 100 * 300 + 7  # a point line of column 100: chunk 5 of 20-column chunks
    parts = lines[bad_line - 1].split()
    lines[bad_line - 1] = " ".join(["1.5", "x2"] + parts[2:]) + "\n"
    bad = tmp_path / "bad.ptx"
    bad.write_text("".join(lines))
    store = tmp_path / "bad.zarr"
    res = subprocess.run([sys.executable, "-m", "furnace_wall.pipeline.cli", "run", str(bad), "--out",
                          str(store), "--workers", "2"], env=ENV, capture_output=True,
                         text=True, timeout=600)
    assert res.returncode == 2, res.stderr
    err = [ln for ln in res.stderr.splitlines() if ln.startswith("error:")]
    assert len(err) == 1, res.stderr
    assert f"{bad}:{bad_line}:" in err[0]
    assert "stage ingest" in err[0] and "scan 0" in err[0] and "chunk" in err[0]
    assert "KilledWorker" not in res.stderr
    assert not store.exists()


def test_a_failed_job_is_not_held_up_by_the_fit_warm_up(paper_job, tmp_path, monkeypatch):
    """The fit stage's code loads in a thread while the workers ingest; bad input stops the
    job at once all the same (the thread is waited for a short while only)."""
    from furnace_wall.pipeline import job as job_module
    from furnace_wall.pipeline.stages import fit as fit_stage
    from furnace_wall.storage.errors import FurnaceError

    release = threading.Event()
    calls = []

    def slow_warm_up(cfg):
        calls.append(time.perf_counter())
        release.wait(60)

    monkeypatch.setattr(fit_stage, "warm_up", slow_warm_up)
    bad = tmp_path / "bad.ptx"
    bad.write_text("garbage\n1 2 3\n")
    cfg = dataclasses.replace(load_job(str(paper_job.job), env={}), scans=(str(bad),),
                              store=str(tmp_path / "bad.zarr"))
    try:
        with Runner(None, workers=1) as runner:
            t0 = time.perf_counter()
            with pytest.raises(FurnaceError, match="bad.ptx:1:"):
                run_job(cfg, runner)
            waited = time.perf_counter() - t0
        assert len(calls) == 1  # it did run beside the job
        assert waited < job_module.WARM_UP_WAIT_S + 5.0
    finally:
        release.set()
