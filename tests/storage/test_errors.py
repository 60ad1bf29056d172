"""The service's exception types: each is a FurnaceError and the builtin a caller would catch,
says where, and crosses a process boundary (pickle, as Dask sends it) unchanged."""

from __future__ import annotations

import pickle

import pytest

from furnace_wall.storage.errors import (
    E57FormatError,
    FurnaceError,
    JobError,
    NoSpaceError,
    PTXFormatError,
    StoreError,
)


@pytest.mark.parametrize(("cls", "builtin"), [(PTXFormatError, ValueError), (JobError, ValueError),
                                              (StoreError, OSError), (NoSpaceError, OSError),
                                              (E57FormatError, ValueError)])
def test_each_error_is_a_furnace_error_and_its_builtin(cls, builtin):
    assert issubclass(cls, FurnaceError) and issubclass(cls, builtin)
    assert issubclass(FurnaceError, Exception) and not issubclass(FurnaceError, OSError | ValueError)


def test_no_space_is_a_store_error():
    assert issubclass(NoSpaceError, StoreError)
    assert not issubclass(StoreError, NoSpaceError)
    assert not issubclass(JobError, OSError) and not issubclass(StoreError, ValueError)


def test_a_ptx_error_names_the_file_and_line():
    e = PTXFormatError("/d/a.ptx", 12, "line has 5 values")
    assert (e.path, e.line, e.message) == ("/d/a.ptx", 12, "line has 5 values")
    assert str(e) == "/d/a.ptx:12: line has 5 values"
    e = PTXFormatError("/d/a.ptx", None, "file is empty")
    assert str(e) == "/d/a.ptx: file is empty" and e.line is None
    e = PTXFormatError("/d/a.ptx", 0, "x")  # a line 0 is a line, not "no line"
    assert str(e) == "/d/a.ptx:0: x"


def test_an_e57_error_names_the_file():
    e = E57FormatError("/d/a.e57", "not an E57 file")
    assert (e.path, e.message, str(e)) == ("/d/a.e57", "not an E57 file",
                                           "/d/a.e57: not an E57 file")


@pytest.mark.parametrize("err", [PTXFormatError("a.ptx", 3, "bad"), PTXFormatError("a.ptx", None, "x"),
                                 E57FormatError("b.e57", "bad"), JobError("j: bad"),
                                 StoreError("s: bad"), NoSpaceError("s: full")])
def test_errors_cross_a_process_boundary_unchanged(err):
    back = pickle.loads(pickle.dumps(err))
    assert type(back) is type(err) and str(back) == str(err) and back.args == err.args
    for a in ("path", "line", "message"):
        assert getattr(back, a, None) == getattr(err, a, None)
