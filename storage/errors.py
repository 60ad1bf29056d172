"""The service's exception types: one tree, each also the builtin a caller would catch."""

from __future__ import annotations


class FurnaceError(Exception):
    """Base of every error the service raises on purpose (the CLI prints it and exits 2)."""


class PTXFormatError(FurnaceError, ValueError):
    """A PTX file that cannot be read: names the file, the 1-based line and what is wrong."""

    def __init__(self, path: str, line: int | None, message: str) -> None:
        self.path = str(path)
        self.line = line
        self.message = message
        where = f"{self.path}:{line}" if line is not None else self.path
        super().__init__(f"{where}: {message}")

    def __reduce__(self):  # noqa: ANN204 - exceptions cross process boundaries (Dask workers)
        return (type(self), (self.path, self.line, self.message))


class JobError(FurnaceError, ValueError):
    """A job file or command-line parameter that is wrong (names the file or option)."""


class StoreError(FurnaceError, OSError):
    """A furnace store that is missing, incomplete or of another job."""


class NoSpaceError(StoreError):
    """The store's file system is full: the store is kept, not marked complete, and the same
    command resumes once there is space (the CLI exits 1: the input is not at fault)."""


class E57FormatError(FurnaceError, ValueError):
    """An E57 file that cannot be read or gridded: names the file and what is wrong."""

    def __init__(self, path: str, message: str) -> None:
        self.path = str(path)
        self.message = message
        super().__init__(f"{self.path}: {message}")

    def __reduce__(self):  # noqa: ANN204 - exceptions cross process boundaries (Dask workers)
        return (type(self), (self.path, self.message))
