"""Tests of the Runner's task groups (``submit`` / ``Pending``) on the local schedulers and on a
local cluster: results in item order whatever finishes first, items added while others run, a
task's own exception stopping the group."""

from __future__ import annotations

import time

import pytest

from furnace_wall.pipeline.runner import Runner
from furnace_wall.storage.errors import FurnaceError


def slow_square(x: int, delay_s: float) -> int:
    time.sleep(delay_s * (x % 3))
    return x * x


def fail_on(x: int, bad: int) -> int:
    if x == bad:
        raise FurnaceError(f"item {x} is bad")
    time.sleep(0.05)
    return x


@pytest.fixture(scope="module", params=["sync", "threads", "cluster"])
def runner(request):
    r = Runner(None, workers=2) if request.param == "cluster" else Runner(request.param)
    with r:
        yield r


def test_results_in_item_order_with_items_added_later(runner):
    before = runner.tasks
    p = runner.submit("sq", slow_square, [5, 4, 3], 0.02)
    seen = {}
    for i, res in p.completed():
        seen[i] = res
        if len(p) == 3:
            p.extend([2, 1])
    seen.update(p.completed())   # the items added since
    assert seen == {0: 25, 1: 16, 2: 9, 3: 4, 4: 1}
    assert p.result() == [25, 16, 9, 4, 1]
    assert runner.tasks - before == 5
    assert runner.distributed == (runner.client is not None)


def test_an_empty_group_and_map(runner):
    p = runner.submit("none", slow_square, [], 0.0)
    assert p.result() == []
    assert runner.map("sq", slow_square, [3, 2], 0.0) == [9, 4]


def test_a_task_error_is_raised_as_it_was_raised(runner):
    p = runner.submit("fail", fail_on, list(range(6)), 2)
    with pytest.raises(FurnaceError, match="item 2 is bad"):
        p.result()
    # the runner is still usable after a failed group
    assert runner.map("sq", slow_square, [7], 0.0) == [49]


def link(item: tuple[str, int], before: tuple[str, ...] | None, delay_s: float) -> tuple[str, ...]:
    """One link of a chain: what the links before it found, and its own item."""
    name, k = item
    time.sleep(delay_s * (k % 2))
    got = () if before is None else before
    if got and got[-1][0] != name:
        raise AssertionError(f"{item} was given another chain's result {got}")
    return (*got, f"{name}{k}")


def test_chained_items_take_the_result_of_the_one_before(runner):
    before = runner.tasks
    # three chains of different lengths, ordered link by link as the ingest stage does
    chains = {"a": 4, "b": 1, "c": 3}
    items, after, index = [], [], {}
    for k in range(max(chains.values())):
        for name, n in chains.items():
            if k < n:
                index[name, k] = len(items)
                items.append((name, k))
                after.append(index[name, k - 1] if k else None)
    p = runner.submit("link", link, [], 0.02)
    p.extend(items[:4], after[:4])
    p.extend(items[4:], after[4:])  # waiting for items of the first call
    want = [tuple(f"{n}{j}" for j in range(k + 1)) for n, k in items]
    assert p.result() == want
    assert runner.tasks - before == len(items)
    with pytest.raises(ValueError, match="earlier one"):
        runner.submit("link", link, [], 0.0).extend([("a", 0)], [0])


def _worker_environment() -> dict[str, str | None]:
    import os

    from furnace_wall.pipeline.tuning import WORKER_MALLOC

    names = ("NUMBA_NUM_THREADS", "ZARR_THREADING__MAX_WORKERS", *WORKER_MALLOC)
    return {k: os.environ.get(k) for k in names}


def _faults_of_two_arrays(n_bytes: int) -> tuple[int, int]:
    """Page faults of touching an array of ``n_bytes``, then of a second one after the first
    is freed (run in a worker, as a task would)."""
    import resource

    import numpy as np

    def touch() -> int:
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        a = np.ones(n_bytes, dtype=np.uint8)
        faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
        del a
        return faults

    return touch(), touch()


def test_local_workers_are_single_threaded_and_keep_freed_memory():
    """One thread a worker for numba and Zarr's codecs, and malloc settings that keep freed
    arrays for the next task: a 100 MB array (larger than glibc's highest mmap threshold) freed
    and allocated again is not faulted in again (with Dask's 64 KiB trim threshold, or glibc's
    defaults, every such array is fresh pages)."""
    from furnace_wall.pipeline.tuning import WORKER_MALLOC

    with Runner(None, workers=1) as r:
        env = r.client.run(_worker_environment)
        faults = r.client.run(_faults_of_two_arrays, 100_000_000)
    assert list(env.values()) == [{"NUMBA_NUM_THREADS": "1", "ZARR_THREADING__MAX_WORKERS": "1",
                                   **WORKER_MALLOC}]
    (first, second), = faults.values()
    assert first > 0
    assert second <= first // 10, (first, second)


def _housekeeping() -> dict[str, object]:
    import dask
    import distributed  # noqa: F401 - its defaults join dask's config when it is imported

    return {k: dask.config.get(k) for k in ("distributed.admin.tick.interval",
                                             "distributed.admin.system-monitor.interval",
                                             "distributed.worker.memory.monitor-interval",
                                             "distributed.worker.profile.enabled")}


def _tick_ms(dask_scheduler=None, dask_worker=None) -> float:
    server = dask_scheduler if dask_scheduler is not None else dask_worker
    return server.periodic_callbacks["tick"].callback_time


def test_local_cluster_housekeeping_is_light_and_the_profiler_on_for_a_report(tmp_path):
    """The local cluster's workers run with LOCAL_CLUSTER_CONFIG (Dask's default event-loop
    ticks, monitors and profiler took ~3 % of a core a worker on an idle cluster); a
    performance report needs the profiler, so it stays on then; the caller's own config is
    left as it was."""
    from furnace_wall.pipeline.tuning import LOCAL_CLUSTER_CONFIG

    before = _housekeeping()
    with Runner(None, workers=1) as r:
        got, = r.client.run(_housekeeping).values()
        ticks = r.client.run_on_scheduler(_tick_ms), *r.client.run(_tick_ms).values()
    assert got == LOCAL_CLUSTER_CONFIG
    assert ticks == (500, 500)  # the scheduler's (in this process) and the worker's
    report = tmp_path / "report.html"
    with Runner(None, workers=1, performance_report=str(report)) as r:
        got, = r.client.run(_housekeeping).values()
    assert got["distributed.worker.profile.enabled"] is True
    assert report.exists()
    assert _housekeeping() == before


def test_a_performance_report_without_bokeh_is_a_clear_error(monkeypatch, tmp_path):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "bokeh" else real(name, *a))
    with pytest.raises(FurnaceError, match=r"report\.html: .*needs bokeh.*furnace-wall\[dashboard\]"):
        with Runner(None, workers=1, performance_report=str(tmp_path / "report.html")):
            pass
    assert not (tmp_path / "report.html").exists()


def test_the_command_lines_driver_keeps_freed_memory_too():
    """The command line gives its own process the workers' malloc settings: on the local
    schedulers every task runs there, and on a cluster the driver's own arrays (the fits' sample
    in the map frame) were fresh pages each time. Checked in a fresh process: one that freed
    large arrays before (other tests) has pages to give the first array too."""
    import inspect
    import json
    import subprocess
    import sys
    import textwrap

    code = "\n".join([
        textwrap.dedent(inspect.getsource(_faults_of_two_arrays)),
        "from furnace_wall.pipeline.tuning import keep_freed_memory",
        "import json",
        "ok = keep_freed_memory()",
        "print(json.dumps([bool(ok), *_faults_of_two_arrays(100_000_000)]))",
    ])
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    ok, first, second = json.loads(out.stdout.strip().splitlines()[-1])
    assert ok
    assert first > 0
    assert second <= first // 10, (first, second)


def test_using_a_runner_leaves_the_callers_process_alone(monkeypatch):
    """A library user's process keeps its malloc settings and its loggers' levels: only the
    command line tunes the process it runs in."""
    import logging

    from furnace_wall.pipeline import cli, tuning

    calls = []
    monkeypatch.setattr(tuning, "keep_freed_memory", lambda: calls.append("malloc"))
    monkeypatch.setattr(tuning, "quiet_distributed", lambda: calls.append("logger"))
    dist = logging.getLogger("distributed")
    monkeypatch.setattr(dist, "level", logging.DEBUG)
    for scheduler in ("sync", "threads", None):
        with Runner(scheduler, workers=1) as r:
            assert r.map("sq", slow_square, [3], 0.0) == [9]
    assert calls == []
    assert dist.level == logging.DEBUG
    with cli._runner("sync", None, None, None):
        pass
    assert calls == ["malloc"]
    with cli._runner(None, None, 1, None):
        pass
    assert calls == ["malloc", "malloc", "logger"]
