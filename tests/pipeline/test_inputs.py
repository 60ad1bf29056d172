"""The checks of a job's inputs, called directly (the command-line cases are in test_safety.py):
scans missing, folders, unreadable or given twice (by path, link or copy), a scan inside the
store, the store's ``--out`` check, and where a simulation may be written."""

from __future__ import annotations

import json
import os
import shutil

import fsspec
import pytest
from fsspec.implementations.local import LocalFileSystem

from furnace_wall.pipeline import inputs
from furnace_wall.pipeline.config import config_from_scans
from furnace_wall.pipeline.inputs import (
    PROBE_BYTES,
    check_job,
    check_scans,
    check_simulation_out,
    normalise_location,
)
from furnace_wall.storage.errors import JobError, StoreError


def write(path, data: bytes) -> str:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    return str(path)


def raises_job_error(scans, message: str, where: str = "job") -> None:
    with pytest.raises(JobError) as info:
        check_scans(scans, where=where)
    assert str(info.value) == message


# ------------------------------------------------------------------ locations


def test_a_local_path_is_absolute_with_its_links_resolved(tmp_path, monkeypatch):
    real = tmp_path / "real"
    real.mkdir()
    (tmp_path / "link").symlink_to(real)
    monkeypatch.chdir(tmp_path)
    want = os.path.realpath(str(real / "a.ptx"))
    assert normalise_location("link/a.ptx") == want
    assert normalise_location("./real/../real/a.ptx") == want
    assert normalise_location(f"file://{tmp_path}/link/a.ptx") == want


@pytest.mark.parametrize(("url", "want"), [("memory://b/x/", "memory://b/x"),
                                           ("memory://b/x//y/../z", "memory://b/x/z"),
                                           ("memory:///b/x", "memory://b/x")])
def test_a_url_is_its_protocol_and_its_normal_path(url, want):
    assert normalise_location(url) == want


def test_a_protocol_of_several_names_is_spelt_by_its_first():
    """s3:// and s3a:// are one object store (s3fs takes both): one spelling, the first name,
    so a batch whose furnaces write s3a://b/x and s3://b/x/ sees one store. No request is made."""
    pytest.importorskip("s3fs")
    assert normalise_location("s3://b/x/") == "s3://b/x"
    assert normalise_location("s3a://b/x") == "s3://b/x"


# ------------------------------------------------------------------ scans


def test_good_scans_pass(tmp_path):
    a = write(tmp_path / "a.ptx", b"a" * 10)
    b = write(tmp_path / "b.ptx", b"bb" * 10)
    check_scans([a, b])
    check_scans([])


def test_a_missing_scan_and_a_folder_are_named(tmp_path):
    a = write(tmp_path / "a.ptx", b"x")
    gone = str(tmp_path / "gone.ptx")
    raises_job_error([a, gone], f"{gone}: no such scan file")
    raises_job_error([a, str(tmp_path)], f"{tmp_path}: is a folder, not a scan file")


def test_a_scan_that_cannot_be_looked_at_is_named(tmp_path, monkeypatch):
    a = write(tmp_path / "a.ptx", b"x")

    def refuse(self, path, **kw):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(LocalFileSystem, "isdir", refuse)
    raises_job_error([a], f"{a}: no permission to read the scan file")


@pytest.mark.parametrize("how", ["same-path", "dot-path", "symlink"])
def test_a_scan_given_twice_names_both(tmp_path, how):
    a = write(tmp_path / "scans" / "a.ptx", b"x" * 100)
    other = write(tmp_path / "scans" / "o.ptx", b"o")
    if how == "same-path":
        again = a
    elif how == "dot-path":
        again = str(tmp_path / "scans" / "." / "a.ptx")
    else:
        (tmp_path / "l.ptx").symlink_to(a)
        again = str(tmp_path / "l.ptx")
    raises_job_error([a, other, again],
                     f"{again}: the same scan file as {a}, given twice in the batch", "batch")


def test_a_copy_names_both(tmp_path):
    data = os.urandom(300)
    a = write(tmp_path / "a.ptx", data)
    b = write(tmp_path / "b.ptx", b"b" * 300)  # same size, other bytes
    c = write(tmp_path / "c" / "a.ptx", data)
    raises_job_error([a, b, c], f"{c}: holds the same bytes as {a} (a copy of the same scan?), "
                     "given twice in the job")
    check_scans([a, b])


@pytest.mark.parametrize("size", [PROBE_BYTES + 10, 2 * PROBE_BYTES + 10, 3 * PROBE_BYTES])
@pytest.mark.parametrize("where", ["first", "last"])
def test_scans_that_differ_in_a_probed_byte_are_not_copies(tmp_path, size, where):
    """The first and the last PROBE_BYTES are compared: one byte differing in either tells them
    apart, whatever the size."""
    data = bytearray(os.urandom(size))
    a = write(tmp_path / "a.ptx", bytes(data))
    i = 0 if where == "first" else size - 1
    data[i] ^= 0xFF
    b = write(tmp_path / "b.ptx", bytes(data))
    check_scans([a, b])
    assert inputs._scan_identity(a)[0] == size
    assert inputs._scan_identity(a) != inputs._scan_identity(b)


def test_the_middle_of_a_large_scan_is_not_compared(tmp_path):
    """Between the probes nothing is read: such files are taken for copies (the documented
    cost of not reading every byte of every scan)."""
    data = bytearray(os.urandom(2 * PROBE_BYTES + 10))
    a = write(tmp_path / "a.ptx", bytes(data))
    data[PROBE_BYTES + 5] ^= 0xFF
    b = write(tmp_path / "b.ptx", bytes(data))
    with pytest.raises(JobError, match="holds the same bytes as"):
        check_scans([a, b])


def test_only_scans_of_one_size_are_read(tmp_path, monkeypatch):
    a = write(tmp_path / "a.ptx", b"a" * 10)
    b = write(tmp_path / "b.ptx", b"b" * 11)
    c = write(tmp_path / "c.ptx", b"c" * 11)
    empty = write(tmp_path / "e.ptx", b"")
    one = write(tmp_path / "o.ptx", b"o")
    read = []
    real = inputs._scan_identity
    monkeypatch.setattr(inputs, "_scan_identity", lambda url: read.append(url) or real(url))
    check_scans([a, b, empty, c, one])
    assert read == [b, c]


MIB = 1 << 20


@pytest.mark.parametrize(("at", "copy"), [(MIB - 1, False), (MIB, True), (2 * MIB - 1, True),
                                          (2 * MIB, False), (3 * MIB - 1, False)])
def test_the_probes_are_the_first_and_the_last_mib(tmp_path, at, copy):
    """Of two 3 MiB scans differing in one byte: told apart when it is in the first or the last
    MiB, taken for copies when it is in the middle one."""
    assert PROBE_BYTES == MIB
    data = bytearray(3 * MIB)
    a = write(tmp_path / "a.ptx", bytes(data))
    data[at] = 1
    b = write(tmp_path / "b.ptx", bytes(data))
    if copy:
        with pytest.raises(JobError, match="holds the same bytes as"):
            check_scans([a, b])
    else:
        check_scans([a, b])


def test_a_scan_that_cannot_be_read_for_its_bytes_is_named(tmp_path, monkeypatch):
    a = write(tmp_path / "a.ptx", b"a" * 10)
    b = write(tmp_path / "b.ptx", b"b" * 10)

    def refuse(url):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(inputs, "_scan_identity", refuse)
    raises_job_error([a, b], f"{a}: no permission to read the scan file")


def test_scans_on_an_object_store_are_checked_the_same():
    fs = fsspec.filesystem("memory")
    try:
        fs.pipe_file("/inp/a.ptx", b"1" * 50)
        fs.pipe_file("/inp/b.ptx", b"1" * 50)
        fs.pipe_file("/inp/c.ptx", b"2" * 50)
        fs.mkdir("/inp/dir")
        check_scans(["memory://inp/a.ptx", "memory://inp/c.ptx"])
        raises_job_error(["memory://inp/a.ptx", "memory://inp/a.ptx/"],
                         "memory://inp/a.ptx/: the same scan file as memory://inp/a.ptx, "
                         "given twice in the job")
        raises_job_error(["memory://inp/a.ptx", "memory://inp/b.ptx"],
                         "memory://inp/b.ptx: holds the same bytes as memory://inp/a.ptx (a copy "
                         "of the same scan?), given twice in the job")
        raises_job_error(["memory://inp/x.ptx"], "memory://inp/x.ptx: no such scan file")
    finally:
        fs.rm("/inp", recursive=True)


# ------------------------------------------------------------------ the job


def test_a_scan_inside_the_store_is_refused_and_one_beside_it_is_not(tmp_path):
    store = tmp_path / "s.zarr"
    inside = write(store / "scans" / "a.ptx", b"x")
    beside = write(tmp_path / "s.zarr2" / "a.ptx", b"y")  # a name that starts with the store's
    with pytest.raises(JobError) as info:
        check_job(config_from_scans([beside, inside], str(store) + "/"))
    assert str(info.value) == (f"{inside}: the scan is inside the store {store}/; move it out "
                               "first")
    shutil.rmtree(store)
    check_job(config_from_scans([beside], str(store)))
    assert not store.exists()  # the check writes nothing


def test_the_job_checks_its_scans_before_its_store(tmp_path):
    gone = str(tmp_path / "gone.ptx")
    with pytest.raises(JobError, match="no such scan file"):
        check_job(config_from_scans([gone], str(tmp_path / "f.txt" / "s.zarr")))


def test_the_job_checks_its_out(tmp_path):
    scan = write(tmp_path / "a.ptx", b"x")
    user = write(tmp_path / "f.txt", b"keep")
    with pytest.raises(StoreError, match="is a file") as info:
        check_job(config_from_scans([scan], user))
    assert "--force" not in str(info.value).split(";")[1]
    with pytest.raises(StoreError, match=r"\(--force replaces only furnace stores\)"):
        check_job(config_from_scans([scan], user), force=True)
    assert (tmp_path / "f.txt").read_bytes() == b"keep"


# ------------------------------------------------------------------ where a simulation goes


def test_a_simulation_goes_to_a_new_or_empty_folder(tmp_path):
    check_simulation_out(tmp_path / "new")
    check_simulation_out(tmp_path / "a" / "b" / "c")
    (tmp_path / "empty").mkdir()
    check_simulation_out(tmp_path / "empty")
    check_simulation_out(os.fspath(tmp_path / "empty"))
    assert sorted(os.listdir(tmp_path)) == ["empty"]


def test_a_simulation_is_not_written_under_or_at_a_file(tmp_path):
    write(tmp_path / "f.txt", b"keep")
    for out in (tmp_path / "f.txt" / "sim", tmp_path / "f.txt" / "a" / "sim"):
        with pytest.raises(JobError) as info:
            check_simulation_out(out)
        assert str(info.value) == f"{out}: is under {tmp_path / 'f.txt'}, which is a file, not a folder"
    with pytest.raises(JobError) as info:
        check_simulation_out(tmp_path / "f.txt")
    assert str(info.value) == f"{tmp_path / 'f.txt'}: is a file; a simulation is written to a folder"


@pytest.mark.parametrize(("truth", "ours"), [
    ({"preset": "paper", "patches": []}, True),
    ({"preset": "paper"}, False),
    ({"patches": []}, False),
    (["preset", "patches"], False),
    (None, False),   # no truth.json at all
    (b"{not json", False),
    (b"\xff\xfe", False),
])
def test_a_folder_with_files_must_hold_an_earlier_simulation(tmp_path, truth, ours):
    out = tmp_path / "sim"
    write(out / "notes.txt", b"mine")
    if isinstance(truth, bytes):
        write(out / "truth.json", truth)
    elif truth is not None:
        write(out / "truth.json", json.dumps(truth).encode())
    if ours:
        check_simulation_out(out)
    else:
        with pytest.raises(JobError) as info:
            check_simulation_out(out)
        assert str(info.value) == (f"{out}: a folder that holds files and no simulation of this "
                                   "service (no simulator truth.json); choose a new or empty "
                                   "folder")
    assert (out / "notes.txt").read_bytes() == b"mine"


def test_a_truth_json_that_is_a_folder_is_not_a_simulation(tmp_path):
    out = tmp_path / "sim"
    (out / "truth.json").mkdir(parents=True)
    with pytest.raises(JobError, match="no simulator truth.json"):
        check_simulation_out(out)
