"""Ownership of stores: the marker, what ``--out`` may be, and removal of only the store's own
entries, on a local folder and on an fsspec object store (``memory://``)."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import uuid
from pathlib import Path

import fsspec
import pytest

from furnace_wall.storage import ownership
from furnace_wall.storage.errors import StoreError
from furnace_wall.storage.ownership import MARKER, OutKind, check_out, out_kind
from furnace_wall.storage.store import FurnaceStore, remove_store


def tree_digest(root: Path) -> str:
    """Every path, file byte and folder under ``root`` (hidden ones too)."""
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        h.update(str(p.relative_to(root)).encode() + b"\0")
        if p.is_file():
            h.update(p.read_bytes())
    return h.hexdigest()


def user_folder(root: Path) -> Path:
    """A user's folder: files, a hidden file, a subfolder with a file and an empty one."""
    root.mkdir(parents=True, exist_ok=True)
    (root / "keep.txt").write_text("keep\n")
    (root / ".hidden").write_bytes(b"\x00\x01secret")
    (root / "sub").mkdir()
    (root / "sub" / "deep.csv").write_text("a,b\n1,2\n")
    (root / "empty-sub").mkdir()
    return root


def test_a_new_store_carries_the_marker_first_and_in_its_attributes(tmp_path):
    url = str(tmp_path / "s.zarr")
    store = FurnaceStore.create(url, attrs={"job": {}})
    marker = json.loads((tmp_path / "s.zarr" / MARKER).read_text())
    assert marker["software"] == "furnace-wall" and marker["created_folder"] is True
    assert store.attrs[ownership.MARKER_ATTR]["store_id"] == marker["store_id"]
    assert out_kind(url) is OutKind.furnace


@pytest.mark.parametrize("what", ["folder", "file", "under-file", "zarr-of-another"])
def test_anything_that_is_not_a_furnace_store_is_refused_and_kept(tmp_path, what):
    home = user_folder(tmp_path / "home")
    if what == "folder":
        out = home
    elif what == "file":
        out = home / "keep.txt"
    elif what == "under-file":
        out = home / "keep.txt" / "s.zarr"
    else:
        import zarr

        zarr.open_group(str(home / "theirs.zarr"), mode="w").attrs["x"] = 1
        out = home / "theirs.zarr"
    before = tree_digest(tmp_path)
    for force in (False, True):
        with pytest.raises(StoreError, match=str(out)):
            FurnaceStore.create(str(out), attrs={}, overwrite=force)
        with pytest.raises(StoreError):
            check_out(str(out), force=force)
    if what != "under-file":
        with pytest.raises(StoreError, match="not a furnace store"):
            remove_store(str(out))
    assert tree_digest(tmp_path) == before


def test_an_empty_folder_is_accepted_and_kept_when_the_store_is_removed(tmp_path):
    home = user_folder(tmp_path / "home")
    out = home / "empty-sub"
    before = tree_digest(tmp_path)
    store = FurnaceStore.create(str(out), attrs={})
    store.points.create(0, columns=4, rows=3, chunk_columns=2, has_rgb=False,
                        origin=(0.0, 0.0, 0.0), attrs={})
    store.ledger.mark_done("ingest", "s0-c0", {})
    assert json.loads((out / MARKER).read_text())["created_folder"] is False
    remove_store(str(out))
    assert out.is_dir() and not any(out.iterdir())
    assert tree_digest(tmp_path) == before


def test_removal_and_force_delete_only_the_stores_own_entries(tmp_path):
    home = user_folder(tmp_path / "home")
    url = str(home / "s.zarr")
    store = FurnaceStore.create(url, attrs={"fingerprint": "a"})
    store.points.create(0, columns=4, rows=3, chunk_columns=2, has_rgb=False,
                        origin=(0.0, 0.0, 0.0), attrs={})
    store.staging.write("sections/t0", {"a": __import__("numpy").zeros(2)}, [2])
    # the user's notes put inside the store are not the service's to delete
    (home / "s.zarr" / "notes.txt").write_text("mine")
    (home / "s.zarr" / ".mine").mkdir()
    (home / "s.zarr" / ".mine" / "x").write_text("x")
    siblings = {p.name: tree_digest(p) if p.is_dir() else p.read_bytes()
                for p in home.iterdir() if p.name != "s.zarr"}
    new = FurnaceStore.create(url, attrs={"fingerprint": "b"}, overwrite=True)
    assert "points" not in new.root and new.attrs["fingerprint"] == "b"
    assert (home / "s.zarr" / "notes.txt").read_text() == "mine"
    assert not (home / "s.zarr" / "_staging").exists()
    # a replaced store keeps what its first creation knew: the run made the folder
    assert json.loads((home / "s.zarr" / MARKER).read_text())["created_folder"] is True
    remove_store(url)
    assert sorted(p.name for p in (home / "s.zarr").iterdir()) == [".mine", "notes.txt"]
    assert siblings == {p.name: tree_digest(p) if p.is_dir() else p.read_bytes()
                        for p in home.iterdir() if p.name != "s.zarr"}
    (home / "s.zarr" / "notes.txt").unlink()
    (home / "s.zarr" / ".mine" / "x").unlink()
    (home / "s.zarr" / ".mine").rmdir()
    FurnaceStore.create(url, attrs={})  # the empty folder is the user's now: it stays
    remove_store(url)
    assert (home / "s.zarr").is_dir()
    (home / "s.zarr").rmdir()
    FurnaceStore.create(url, attrs={})
    remove_store(url)
    assert not (home / "s.zarr").exists()  # made by the run, empty: gone


def test_a_store_of_an_earlier_version_without_the_marker_is_still_a_furnace_store(tmp_path):
    import zarr

    url = str(tmp_path / "old.zarr")
    zarr.open_group(url, mode="w", zarr_format=3).attrs.update(
        {"format_version": 2, "fingerprint": "x", "stages": {}})
    assert out_kind(url) is OutKind.furnace
    FurnaceStore.create(url, attrs={}, overwrite=True)
    assert out_kind(url) is OutKind.furnace


def test_a_torn_store_holding_only_its_marker_is_the_services(tmp_path):
    """A run killed between the marker and the root metadata leaves a folder the next run may
    write (and so does --force)."""
    url = str(tmp_path / "t.zarr")
    os.makedirs(url)
    ownership.write_marker(url, created_folder=True, store_id="x")
    assert out_kind(url) is OutKind.furnace
    FurnaceStore.create(url, attrs={})
    assert FurnaceStore.open(url).format_version == 2


def test_an_object_store_follows_the_same_rules():
    fs = fsspec.filesystem("memory")
    bucket = f"own-{uuid.uuid4().hex}"
    try:
        fs.pipe_file(f"/{bucket}/theirs/data.bin", b"theirs")
        with pytest.raises(StoreError, match="not a furnace store"):
            FurnaceStore.create(f"memory://{bucket}/theirs", attrs={}, overwrite=True)
        assert fs.cat_file(f"/{bucket}/theirs/data.bin") == b"theirs"
        url = f"memory://{bucket}/s.zarr"
        store = FurnaceStore.create(url, attrs={})
        store.points.create(0, columns=2, rows=2, chunk_columns=2, has_rgb=False,
                            origin=(0.0, 0.0, 0.0), attrs={})
        fs.pipe_file(f"/{bucket}/s.zarr/readme.txt", b"mine")
        assert out_kind(url) is OutKind.furnace
        FurnaceStore.create(url, attrs={}, overwrite=True)
        remove_store(url)
        assert fs.cat_file(f"/{bucket}/s.zarr/readme.txt") == b"mine"
        assert not fs.exists(f"/{bucket}/s.zarr/zarr.json")
        assert not fs.exists(f"/{bucket}/s.zarr/{MARKER}")
    finally:
        fs.rm(f"/{bucket}", recursive=True)


@pytest.fixture
def read_only_folder(tmp_path):
    """A folder on a read-only bind mount (needs root and mount(8))."""
    src = tmp_path / "ro-src"
    src.mkdir()
    (src / "keep.txt").write_text("keep")
    ro = tmp_path / "ro"
    ro.mkdir()
    try:
        subprocess.run(["mount", "--bind", "-o", "ro", str(src), str(ro)], check=True,
                       capture_output=True)
    except (OSError, subprocess.CalledProcessError) as exc:
        pytest.skip(f"cannot make a read-only bind mount here: {exc}")
    if os.access(ro, os.W_OK):
        subprocess.run(["umount", str(ro)], check=False)
        pytest.skip("the bind mount is not read-only here")
    try:
        yield ro
    finally:
        subprocess.run(["umount", str(ro)], check=False)


def test_a_folder_without_write_permission_is_refused(read_only_folder):
    for url in (read_only_folder / "s.zarr", read_only_folder / "deeper" / "s.zarr"):
        with pytest.raises(StoreError, match="no permission to write"):
            check_out(str(url))
    assert sorted(p.name for p in read_only_folder.iterdir()) == ["keep.txt"]


# ------------------------------------------------------------------ the rules, case by case


@pytest.mark.parametrize("software", ["acme", "other", "furnace-wall2", None])
def test_a_marker_of_other_software_is_not_the_services(tmp_path, software):
    out = tmp_path / "s"
    out.mkdir()
    (out / MARKER).write_text(json.dumps({"software": software, "store_id": "x"}))
    assert ownership.read_marker(str(out)) is None
    assert out_kind(str(out)) is OutKind.other
    (out / MARKER).write_text(json.dumps({"software": "furnace-wall", "store_id": "x"}))
    assert ownership.read_marker(str(out)) == {"software": "furnace-wall", "store_id": "x"}
    assert out_kind(str(out)) is OutKind.furnace


@pytest.mark.parametrize("name", ["points", "_staging", "-old", "+x", "zarr.json"])
def test_a_store_without_its_root_metadata_is_damaged_whatever_its_entries_are_named(
        tmp_path, name):
    """A store holding its marker and an entry of its own (a Zarr node, scratch, root
    metadata in the making) but no root zarr.json is refused (it cannot be resumed), then
    replaced with --force; every owned entry goes, whatever its name."""
    url = tmp_path / "t.zarr"
    url.mkdir()
    ownership.write_marker(str(url), created_folder=True, store_id="x")
    if name == "zarr.json":
        name = "zarr.json.tmp"  # a root write cut short
        (url / name).write_text("{")
    else:
        (url / name).mkdir()
        (url / name / ("zarr.json" if name != "_staging" else "meta.json")).write_text("{}")
    (url / "notes.txt").write_text("mine")
    assert ownership.holds_more_than_marker(str(url))
    with pytest.raises(StoreError, match="without its root metadata"):
        FurnaceStore.create(str(url), attrs={})
    FurnaceStore.create(str(url), attrs={}, overwrite=True)
    assert not (url / name).exists()
    remove_store(str(url))
    assert sorted(p.name for p in url.iterdir()) == ["notes.txt"]


def test_a_store_holding_only_its_marker_and_users_files_holds_nothing_more(tmp_path):
    url = tmp_path / "t.zarr"
    url.mkdir()
    ownership.write_marker(str(url), created_folder=True, store_id="x")
    (url / "-notes").mkdir()  # a folder, but no Zarr node
    (url / "-notes" / "n.txt").write_text("mine")
    (url / "+a.txt").write_text("mine")
    assert not ownership.holds_more_than_marker(str(url))
    remove_store(str(url))
    assert sorted(p.name for p in url.iterdir()) == ["+a.txt", "-notes"]


def test_the_marker_is_removed_last(tmp_path, monkeypatch):
    """A removal cut short (here: the second deletion fails) leaves the marker, so the store is
    still known as the service's; the listing is sorted, which puts the marker first."""
    from fsspec.implementations.local import LocalFileSystem

    url = str(tmp_path / "s.zarr")
    store = FurnaceStore.create(url, attrs={})
    store.points.create(0, columns=2, rows=2, chunk_columns=2, has_rgb=False,
                        origin=(0.0, 0.0, 0.0), attrs={})
    real_ls, real_rm, removed = LocalFileSystem.ls, LocalFileSystem.rm, []
    monkeypatch.setattr(LocalFileSystem, "ls",
                        lambda self, path, detail=True, **kw: sorted(real_ls(self, path, detail,
                                                                             **kw)))

    def rm(self, path, *a, **kw):
        if len(removed) == 1:
            raise OSError(5, "Input/output error")
        removed.append(path)
        return real_rm(self, path, *a, **kw)

    monkeypatch.setattr(LocalFileSystem, "rm", rm)
    with pytest.raises(OSError, match="Input/output error"):
        ownership.remove_owned(url)
    assert (tmp_path / "s.zarr" / MARKER).exists() and out_kind(url) is OutKind.furnace


def test_removing_nothing_is_nothing(tmp_path):
    ownership.remove_owned(str(tmp_path / "absent"))
    assert list(tmp_path.iterdir()) == []


def test_the_force_hint_is_given_only_with_force(tmp_path):
    f = tmp_path / "f.txt"
    f.write_text("keep")
    with pytest.raises(StoreError) as info:
        check_out(str(f))
    assert str(info.value) == (f"{f}: is a file; the service writes only a new path, an empty "
                               "folder or a furnace store; choose another --out")
    with pytest.raises(StoreError) as info:
        check_out(str(f), force=True)
    assert "(--force replaces only furnace stores); choose another --out" in str(info.value)


@pytest.mark.parametrize("missing", [os.W_OK, os.X_OK])
@pytest.mark.parametrize("what", ["empty", "furnace", "absent", "absent-deeper"])
def test_the_write_permission_looked_at_is_the_folders_own_or_its_nearest_parents(
        tmp_path, monkeypatch, what, missing):
    """An existing folder is checked itself, a new path at the nearest folder that exists (a
    folder the user may not write is simulated: the tests run as root, who may write anywhere)."""
    home = tmp_path / "home"
    home.mkdir()
    out = home / "s.zarr"
    if what == "empty":
        out.mkdir()
    elif what == "furnace":
        FurnaceStore.create(str(out), attrs={})
    elif what == "absent-deeper":
        out = home / "a" / "b" / "s.zarr"
    target = home if what.startswith("absent") else out
    real = os.access
    # a folder without the w bit cannot take a new entry, one without the x bit cannot be entered
    monkeypatch.setattr(ownership.os, "access",
                        lambda p, mode: (not mode & missing) if str(p) == str(target)
                        else real(p, mode))
    with pytest.raises(StoreError) as info:
        check_out(str(out))
    assert str(info.value) == f"{out}: no permission to write in {target}"
    monkeypatch.setattr(ownership.os, "access",
                        lambda p, mode: False if str(p) == str(tmp_path) else real(p, mode))
    check_out(str(out))  # a folder above is no matter


def test_a_folder_that_cannot_be_made_is_named_with_the_reason(tmp_path):
    f = tmp_path / "f.txt"
    f.write_text("keep")
    url = str(f / "s.zarr")
    with pytest.raises(StoreError) as info:
        ownership.prepare_folder(url)
    assert str(info.value) == f"{url}: cannot create the store's folder: Not a directory"
    assert ownership.prepare_folder(str(tmp_path / "new")) is True
    assert ownership.prepare_folder(str(tmp_path / "new")) is False
    # an object store has no folders: a prefix of nothing is new, one holding objects is not
    fs = fsspec.filesystem("memory")
    prefix = f"own-{uuid.uuid4().hex}"
    try:
        assert ownership.prepare_folder(f"memory://{prefix}/s.zarr") is True
        fs.pipe_file(f"/{prefix}/s.zarr/{MARKER}", b"{}")
        assert ownership.prepare_folder(f"memory://{prefix}/s.zarr") is False
    finally:
        fs.rm(f"/{prefix}", recursive=True)


def test_a_folder_made_by_another_process_meanwhile_is_not_this_runs(tmp_path, monkeypatch):
    url = tmp_path / "s.zarr"
    real = os.makedirs

    def race(path, *a, **kw):
        real(path)  # the other process wins
        raise FileExistsError(17, "File exists", path)

    monkeypatch.setattr(ownership.os, "makedirs", race)
    assert ownership.prepare_folder(str(url)) is False
    assert url.is_dir()


@pytest.mark.parametrize(("exc", "kind"), [
    (FileNotFoundError(2, "No such file or directory"), OutKind.absent),  # removed meanwhile
    (NotADirectoryError(20, "Not a directory"), OutKind.absent),          # made a file meanwhile
    (PermissionError(13, "Permission denied"), None),
])
def test_a_folder_that_cannot_be_listed(tmp_path, monkeypatch, exc, kind):
    from fsspec.implementations.local import LocalFileSystem

    out = tmp_path / "s.zarr"
    out.mkdir()

    def fail(self, path, detail=True, **kw):
        raise exc

    monkeypatch.setattr(LocalFileSystem, "ls", fail)
    if kind is not None:
        assert out_kind(str(out)) is kind
    else:
        with pytest.raises(StoreError) as info:
            out_kind(str(out))
        assert str(info.value) == f"{out}: cannot look at it: Permission denied"
