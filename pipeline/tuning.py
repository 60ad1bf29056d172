"""Process-wide tuning of the driver and of a cluster's workers: malloc settings, thread counts,
Dask's housekeeping intervals and log levels.

Nothing here is applied by importing or using the library: the ``furnace`` command line tunes
its own process (:func:`tune_driver`), and :class:`furnace_wall.pipeline.runner.Runner` gives a
local cluster it starts :data:`WORKER_ENV`, :data:`WORKER_MALLOC` and
:data:`LOCAL_CLUSTER_CONFIG`; deployed clusters get the same worker settings from
``deploy/dask/furnace.yaml``.
"""

from __future__ import annotations

import ctypes
import logging
from typing import Any

import dask

__all__ = ["LOCAL_CLUSTER_CONFIG", "WORKER_ENV", "WORKER_MALLOC", "keep_freed_memory",
           "quiet_distributed", "tune_driver", "worker_log_level", "worker_pre_spawn_env"]

#: the environment of a local cluster's workers: one single-threaded worker a core, so neither
#: numba (the nanny does not limit it) nor Zarr's codec pool (six threads by default) may start
#: more threads and oversubscribe the cores (``benchmarks/bench_run.py`` shows the difference)
WORKER_ENV = {"NUMBA_NUM_THREADS": "1", "ZARR_THREADING__MAX_WORKERS": "1"}

#: glibc's malloc settings in the workers, set before they start: a worker keeps what it
#: allocates (one arena, no mmap, no trimming) so that task after task reuses its pages instead
#: of faulting in and zeroing fresh ones, which Dask's nanny default (a 64 KiB trim threshold)
#: makes every large array do (``benchmarks/bench_run.py``, per-worker system time in
#: ``benchmarks/bench_profile.py``)
WORKER_MALLOC = {"MALLOC_ARENA_MAX": "1", "MALLOC_MMAP_MAX_": "0",
                 "MALLOC_TRIM_THRESHOLD_": "4294967296", "MALLOC_TOP_PAD_": "268435456"}

#: a local cluster's housekeeping, set for its scheduler, nannies and workers: Dask's default
#: tick (20 ms), system and memory monitors and stack profiler cost an idle cluster CPU time
#: that the stages need (``benchmarks/bench_profile.py``); the dashboard's resource plots only
#: get coarser
LOCAL_CLUSTER_CONFIG: dict[str, Any] = {
    "distributed.admin.tick.interval": "500ms",
    "distributed.admin.system-monitor.interval": "5s",
    "distributed.worker.memory.monitor-interval": "1s",
    "distributed.worker.profile.enabled": False,
}


#: glibc's mallopt() parameter (malloc.h) of each of WORKER_MALLOC's environment variables
_MALLOPT_PARAM = {"MALLOC_ARENA_MAX": -8, "MALLOC_MMAP_MAX_": -4, "MALLOC_TRIM_THRESHOLD_": -1,
                  "MALLOC_TOP_PAD_": -2}


def keep_freed_memory() -> bool:
    """Give this process (the driver, or the only process of a local scheduler) the workers'
    malloc settings (:data:`WORKER_MALLOC`), through glibc's ``mallopt``: freed arrays are
    kept for the next ones instead of being handed back and faulted in again. False where the
    C library is not glibc (nothing is changed)."""
    try:
        libc = ctypes.CDLL("libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    # mallopt takes an int: the trim threshold at its largest
    return all(mallopt(ctypes.c_int(_MALLOPT_PARAM[name]), ctypes.c_int(min(int(v), 2**31 - 1))) == 1
               for name, v in WORKER_MALLOC.items())


def worker_pre_spawn_env() -> dict[str, Any]:
    """Dask's pre-spawn environment of nanny workers with :data:`WORKER_MALLOC` in it."""
    env = dict(dask.config.get("distributed.nanny.pre-spawn-environ", {}) or {})
    env.update(WORKER_MALLOC)
    return env


def quiet_distributed() -> None:
    """Dask's ``distributed`` logger at the root logger's level (INFO at the lowest).

    distributed sets its own logger to INFO when it is imported, so the scheduler and nannies
    of a local cluster (in this process) write some fifty INFO lines to stderr on every run,
    even when the command then reports bad input in the one line it promises; ``furnace -v``
    (root at INFO) still shows them."""
    import distributed  # noqa: F401 - it sets its logger's level when imported: first, then ours

    root = logging.getLogger().getEffectiveLevel()
    logging.getLogger("distributed").setLevel(max(root, logging.INFO))


def worker_log_level() -> int:
    """A local cluster's workers log at ERROR with ``-v`` (root at INFO or lower), else only
    CRITICAL: a task that raises is logged by its worker with its traceback ("Compute
    Failed"), on top of the one-line error the command reports for bad input; the exception
    reaches the driver either way."""
    return logging.ERROR if logging.getLogger().getEffectiveLevel() <= logging.INFO else (
        logging.CRITICAL)


def tune_driver(scheduler: str | None = None) -> None:
    """The command line's tuning of its own process before it runs a job on ``scheduler`` (as
    :class:`~furnace_wall.pipeline.runner.Runner` takes it): the workers' malloc settings
    (:func:`keep_freed_memory`) and, unless the job runs on Dask's local schedulers (which do
    not load ``distributed``), Dask's logger at the command's level (:func:`quiet_distributed`)."""
    keep_freed_memory()
    if scheduler not in ("sync", "threads"):
        quiet_distributed()
