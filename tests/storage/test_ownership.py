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
