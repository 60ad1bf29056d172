"""Progress bars for the stages of a command (rich), or nothing when output is not a terminal."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)


class StageProgress:
    """One bar per stage; records each stage's wall time for the summary."""

    def __init__(self, console: Console | None = None, *, enabled: bool = True) -> None:
        self.console = console or Console(stderr=True)
        self.enabled = enabled
        self.times: dict[str, float] = {}
        self._progress: Progress | None = None

    def __enter__(self) -> StageProgress:
        if self.enabled:
            self._progress = Progress(
                TextColumn("[bold]{task.description:<10}"), BarColumn(), MofNCompleteColumn(),
                TextColumn("tasks"), TimeElapsedColumn(), TimeRemainingColumn(),
                console=self.console, transient=False,
            )
            self._progress.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        if self._progress is not None:
            self._progress.__exit__(None, None, None)
            self._progress = None

    @contextlib.contextmanager
    def stage(self, label: str, total: int) -> Iterator[Callable[[], None]]:
        start = time.perf_counter()
        task = None
        if self._progress is not None:
            task = self._progress.add_task(label, total=total)

        progress = self._progress

        class _Advance:
            """One more task done; ``set_total`` when tasks are added to a running stage."""

            def __call__(self) -> None:
                if progress is not None and task is not None:
                    progress.advance(task)

            def set_total(self, n: int) -> None:
                if progress is not None and task is not None:
                    progress.update(task, total=n)

        try:
            yield _Advance()
        finally:
            self.times[label] = self.times.get(label, 0.0) + time.perf_counter() - start

    @contextlib.contextmanager
    def step(self, label: str) -> Iterator[None]:
        """A stage that runs in the driver (one unit of work)."""
        with self.stage(label, 1) as advance:
            yield
            advance()
