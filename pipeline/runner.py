"""Running a stage's tasks on Dask: a local cluster, a remote scheduler, or a local scheduler.

A :class:`Runner` owns the connection for one command. ``Runner.map`` submits one Dask task per
item, shows a progress bar that follows the tasks as they finish, and returns the results in
item order. A task that raises a :class:`~furnace_wall.storage.errors.FurnaceError` (bad input) stops the
stage: the remaining tasks are cancelled and the error is raised in the caller as it was raised
in the task, with no retries (Dask retries only lost workers, never data errors).

The pieces are Dask's: ``Client.map`` with futures as the arguments of chained tasks,
``distributed.as_completed`` for results as they finish, ``Client.cancel(force=True)``, and
``dask.delayed`` / ``dask.compute`` on the local schedulers. Using a runner does not change the
caller's process: the command line tunes its own (:mod:`furnace_wall.pipeline.tuning`).
"""

from __future__ import annotations

import contextlib
import functools
import importlib.util
import logging
import os
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from typing import Any, Protocol

import dask

from furnace_wall.pipeline.tuning import (
    LOCAL_CLUSTER_CONFIG,
    WORKER_ENV,
    worker_log_level,
    worker_pre_spawn_env,
)
from furnace_wall.storage.errors import FurnaceError

log = logging.getLogger(__name__)

LOCAL_SCHEDULERS = ("sync", "threads")
#: how long a cancelled group waits, at most, for its tasks that had started to end
CANCEL_WAIT_S = 60.0


class Runner:
    """Where the tasks run.

    Parameters
    ----------
    scheduler
        ``None`` or ``"local"``: a new ``LocalCluster`` with one single-threaded worker per
        core; ``"threads"`` / ``"sync"``: Dask's local schedulers in this process; anything
        else: the address of an existing scheduler (``tcp://host:8786``). ``DASK_SCHEDULER_ADDRESS``
        is used when ``scheduler`` is None and it is set.
    workers
        Worker count of a local cluster (default: the number of cores).
    scheduler_file
        A scheduler file written by ``dask scheduler --scheduler-file``.
    progress
        A :class:`furnace_wall.pipeline.progress.Progress`-like object (``stage(label, total)`` context
        manager returning an ``advance()`` callable), or None for no display.
    """

    def __init__(
        self,
        scheduler: str | None = None,
        *,
        workers: int | None = None,
        scheduler_file: str | None = None,
        progress: Any = None,
        performance_report: str | None = None,
    ) -> None:
        if scheduler is None and scheduler_file is None:
            scheduler = os.environ.get("DASK_SCHEDULER_ADDRESS") or None
        self.scheduler = scheduler
        self.scheduler_file = scheduler_file
        self.workers = workers
        self.progress = progress
        self.performance_report = performance_report
        self.client: Any = None
        self.cluster: Any = None
        #: Dask tasks submitted so far (each costs the scheduler time: the run reports them)
        self.tasks = 0
        self._stack = contextlib.ExitStack()

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> Runner:
        if self.scheduler in LOCAL_SCHEDULERS:
            return self
        local = not self.scheduler_file and (not self.scheduler or self.scheduler == "local")
        if local and self.performance_report and importlib.util.find_spec("bokeh") is None:
            # the report is rendered by the scheduler: here, on a local cluster
            raise FurnaceError(f"{self.performance_report}: Dask's performance report needs "
                               "bokeh: pip install 'furnace-wall[dashboard]'")
        from distributed import Client, LocalCluster

        if self.scheduler_file:
            self.client = Client(scheduler_file=self.scheduler_file)
        elif not local:
            self.client = Client(self.scheduler)
        else:
            n = self.workers or os.cpu_count() or 1
            config = {**LOCAL_CLUSTER_CONFIG,
                      "distributed.nanny.pre-spawn-environ": worker_pre_spawn_env()}
            if self.performance_report:  # its profile pages need the workers' profiler
                config.pop("distributed.worker.profile.enabled", None)
            with dask.config.set(config):
                self.cluster = LocalCluster(
                    n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0",
                    env=dict(WORKER_ENV), silence_logs=worker_log_level(),
                )
                self.client = Client(self.cluster)
        self._stack.callback(self._close)
        if self.performance_report:
            from distributed import performance_report

            self._stack.enter_context(performance_report(filename=self.performance_report))
        return self

    def __exit__(self, *exc: object) -> None:
        self._stack.close()

    def _close(self) -> None:
        if self.client is not None:
            self.client.close()
        if self.cluster is not None:
            self.cluster.close()
        self.client = self.cluster = None

    @property
    def dashboard_link(self) -> str | None:
        return None if self.client is None else self.client.dashboard_link

    @property
    def distributed(self) -> bool:
        """True on a Dask cluster (tasks run beside the driver), False on a local scheduler."""
        return self.client is not None

    @property
    def n_workers(self) -> int:
        if self.client is None:
            return 1 if self.scheduler == "sync" else (os.cpu_count() or 1)
        return max(1, len(self.client.scheduler_info(n_workers=-1).get("workers", {})))

    # ------------------------------------------------------------------ running
    def map(self, label: str, fn: Callable[..., Any], items: Sequence[Any],
            *args: Any, **kwargs: Any) -> list[Any]:
        """Run ``fn(item, *args, **kwargs)`` as one Dask task per item; results in item order."""
        items = list(items)
        if not items:
            return []
        return self.submit(label, fn, items, *args, **kwargs).result()

    def submit(self, label: str, fn: Callable[..., Any], items: Sequence[Any],
               *args: Any, priority: int = 0, **kwargs: Any) -> Pending:
        """Start ``fn(item, *args, **kwargs)`` for every item and return at once.

        On a cluster the driver can go on (plan the next tasks, write metadata) while the
        tasks run; :meth:`Pending.extend` adds items as they become known, and
        :meth:`Pending.completed` / :meth:`Pending.result` wait. On the local schedulers the
        tasks run here and now, before ``submit`` returns. A cluster runs tasks of a higher
        ``priority`` first, among those ready (Dask's task priority).
        """
        return Pending(self, label, fn, list(items), args, kwargs, priority=priority)

    def _wait_ended(self, keys: set[Any], timeout_s: float = CANCEL_WAIT_S) -> None:
        """Wait until no worker runs any of ``keys``.

        Home-made because Dask has no wait for it: a cancelled task that had started runs to
        its end on its worker, and a stage's tasks write to the store."""
        assert self.client is not None
        deadline = time.monotonic() + timeout_s
        clear = 0
        while time.monotonic() < deadline:
            try:
                running = self.client.run(_executing_keys)
            except Exception:  # noqa: BLE001 - a worker gone: nothing of it runs any more
                return
            # twice in a row: a task sent to a worker just before the cancel may not be there yet
            clear = clear + 1 if not any(k in keys for ks in running.values() for k in ks) else 0
            if clear == 2:
                return
            time.sleep(0.02)
        logging.getLogger(__name__).warning(
            "cancelled tasks still run after %.0f s; going on without them", timeout_s)

    @contextlib.contextmanager
    def _stage(self, label: str, total: int) -> Iterator[Callable[[], None]]:
        if self.progress is None:
            yield lambda: None
        else:
            with self.progress.stage(label, total) as advance:
                yield advance


class Finishing(Protocol):
    """Work a stage leaves running beside the next one (a :class:`Pending`, or a stage's own
    wrapper of one): ``wait`` raises what failed, ``cancel`` stops what has not run."""

    def wait(self) -> None: ...

    def cancel(self) -> None: ...


class Pending:
    """Tasks of one label started by :meth:`Runner.submit`; results in item order.

    A task that raises stops the whole group: the others are cancelled and the task's own
    exception is raised by :meth:`completed` / :meth:`result` (or :meth:`wait`). A thin layer
    over Dask's futures, kept because a stage adds items while earlier ones run, follows them
    on its progress bar and runs the same way on the local schedulers.
    """

    def __init__(self, runner: Runner, label: str, fn: Callable[..., Any], items: list[Any],
                 args: tuple[Any, ...], kwargs: dict[str, Any], *, priority: int = 0) -> None:
        self.runner = runner
        self.priority = priority
        self.label = label
        self.fn = fn
        self.args = args
        self.kwargs = kwargs
        self._bound = _Bound(fn, args, kwargs)
        self._token = uuid.uuid4().hex[:8]
        self._futures: list[Any] = []
        self._index: dict[Any, int] = {}  # a future's key -> its item's index
        #: Dask's as_completed over every future of the group, fed as items are added
        self._finished: Any = None
        self._results: list[Any] = []
        self._seen: set[int] = set()
        self._got: dict[int, Any] = {}
        self._error: Exception | None = None
        self._stage = runner._stage(label, len(items))
        self._advance = self._stage.__enter__()
        self._open = True
        try:
            self.extend(items)
        except BaseException:
            self.cancel()
            raise

    def __len__(self) -> int:
        return len(self._futures) if self.runner.client is not None else len(self._results)

    def extend(self, items: Sequence[Any], after: Sequence[int | None] | None = None) -> None:
        """Add items (their tasks start now); their results follow the earlier ones.

        With ``after``, item ``i`` waits for the item of index ``after[i]`` in this group (an
        earlier one, here or before; None: none) and is called ``fn(item, its result, *args,
        **kwargs)`` (``fn(item, None, ...)`` for None): chains of tasks, each taking what the
        one before found.
        """
        items = list(items)
        if not items:
            return
        first = len(self)
        if after is not None:
            after = list(after)
            if len(after) != len(items) or any(
                    a is not None and not 0 <= a < first + i for i, a in enumerate(after)):
                raise ValueError("each item can only wait for an earlier one")
        r = self.runner
        r.tasks += len(items)
        set_total = getattr(self._advance, "set_total", None)
        if set_total is not None:
            set_total(len(self) + len(items))
        if r.client is None:
            if self._error is None:  # after a failure the group runs nothing more
                try:
                    self._results += _compute_local(r.scheduler, self._bound, items,
                                                    self._advance, after, self._results)
                except Exception as exc:  # raised by completed() / result(), as on a cluster
                    self._error = exc
            return
        # one map of every run of items that waits only for items before the run
        lo = 0
        while lo < len(items):
            hi = lo + 1
            while hi < len(items) and (after is None or after[hi] is None
                                       or after[hi] < first + lo):
                hi += 1
            keys = [f"{self.label}-{self._token}-{first + i}" for i in range(lo, hi)]
            args = [items[lo:hi]]
            if after is not None:
                args.append([None if a is None else self._futures[a] for a in after[lo:hi]])
            futures = r.client.map(self._bound, *args, pure=False, retries=0,
                                   priority=self.priority, key=keys)
            self._index.update((f.key, first + lo + j) for j, f in enumerate(futures))
            self._futures += futures
            self._as_completed().update(futures)
            lo = hi

    def _as_completed(self) -> Any:
        if self._finished is None:
            from distributed import as_completed

            self._finished = as_completed(with_results=True, raise_errors=True)
        return self._finished

    def completed(self) -> Iterator[tuple[int, Any]]:
        """(item index, result) of every task not yet yielded, as they finish."""
        if self.runner.client is None:
            if self._error is not None:
                self._close()
                raise self._error
            for i, res in enumerate(self._results):
                if i not in self._seen:
                    self._seen.add(i)
                    yield i, res
            return
        try:
            # raises a failed task's own exception; yields the tasks added while it iterates
            for fut, res in self._as_completed():
                i = self._index[fut.key]
                self._seen.add(i)
                self._got[i] = res
                self._advance()
                yield i, res
        except GeneratorExit:
            raise  # the caller stopped early: the tasks go on
        except BaseException:
            self.cancel()
            raise

    def result(self) -> list[Any]:
        """Every result, in item order (waits for the tasks)."""
        self.wait()
        if self.runner.client is None:
            return list(self._results)
        return [self._got[i] for i in range(len(self._futures))]

    def wait(self) -> None:
        """Wait for every task (raises the first failed task's exception)."""
        for _ in self.completed():
            pass
        self._close()

    def cancel(self) -> None:
        """Cancel what has not run yet and wait for what was running to end: a failed stage
        leaves no task behind, and none that writes after the job has cleaned up."""
        if self.runner.client is not None:
            left = [f for f in self._futures if not f.done()]
            if left:
                self.runner.client.cancel(left, force=True)
                self.runner._wait_ended({f.key for f in left})
        self._close()

    def _close(self) -> None:
        if self._open:
            self._open = False
            self._stage.__exit__(None, None, None)


#: worker task states from which a task may still run: a task a worker holds ready when the
#: scheduler's cancel reaches it later than the check would otherwise start after it
_LIVE_STATES = frozenset({"waiting", "ready", "constrained", "executing", "long-running",
                          "cancelled", "resumed"})


def _executing_keys(dask_worker: Any) -> list[Any]:
    """The keys of the tasks a worker runs or may still run (cancelled ones included, until
    they end)."""
    return [key for key, ts in dask_worker.state.tasks.items() if ts.state in _LIVE_STATES]


class _Bound:
    """``fn(item, *args, **kwargs)`` as a callable of the item alone.

    Home-made because Dask walks every task's arguments for collections and futures: a stage's
    constant arguments (plans, every method's reference parameters: nested lists of thousands
    of floats) travel inside it instead, pickled once for all the tasks that share it (driver
    CPU time in ``benchmarks/bench_profile.py``).
    """

    __slots__ = ("fn", "args", "kwargs")

    def __init__(self, fn: Callable[..., Any], args: tuple[Any, ...],
                 kwargs: dict[str, Any]) -> None:
        self.fn = fn
        self.args = args
        self.kwargs = kwargs

    def __call__(self, item: Any, *before: Any) -> Any:
        return self.fn(item, *before, *self.args, **self.kwargs)

    def __reduce__(self) -> tuple[Any, ...]:
        return (_Bound, (self.fn, self.args, self.kwargs))


def _compute_local(scheduler: str | None, fn: Callable[..., Any], items: list[Any],
                   advance: Callable[[], None], after: list[int | None] | None = None,
                   earlier: Sequence[Any] = ()) -> list[Any]:
    """``fn(item)`` of every item (``fn(item, result before)`` with ``after``) as delayed calls
    on Dask's local scheduler ``scheduler``; ``advance()`` after every task."""
    from dask.callbacks import Callback

    # each item, and a result of ``earlier`` (the group's results so far), is bound into the
    # called function, not given as an argument, which Dask would walk looking for collections
    # (a tile job's lists and arrays, item by item: ``benchmarks/bench_profile.py``, driver CPU)
    token = uuid.uuid4().hex[:8]
    first = len(earlier)
    calls: list[Any] = []
    for i, item in enumerate(items):
        key = f"local-{token}-{i}"
        call = functools.partial(fn, item)
        a = None if after is None else after[i]
        if after is None:
            calls.append(dask.delayed(call, pure=False)(dask_key_name=key))
        elif a is None:
            calls.append(dask.delayed(functools.partial(call, None), pure=False)(
                dask_key_name=key))
        elif a >= first:
            calls.append(dask.delayed(call, pure=False)(calls[a - first], dask_key_name=key))
        else:
            calls.append(dask.delayed(functools.partial(call, earlier[a]), pure=False)(
                dask_key_name=key))

    class _Tick(Callback):
        def _posttask(self, key, result, dsk, state, worker_id):  # noqa: ANN001
            advance()

    with _Tick():
        # the graph as built: Dask's optimisation would fuse a chain's links into one task
        results = dask.compute(*calls, scheduler=scheduler, optimize_graph=False)
    return list(results)
