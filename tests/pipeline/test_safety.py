"""Users' data is safe and every bad input is one clear line: ``--out`` at what the service did
not create, scans given twice, batches that cannot finish, corrupt stores, bad truth files and
bad options, each through the command line (exit 2, ``error: WHERE: what``, no traceback, and
nothing of the user's touched)."""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from furnace_wall.pipeline.cli import STATE, main
from furnace_wall.storage.ownership import MARKER
from tests.storage.test_ownership import tree_digest, user_folder

ENV = {**os.environ, "FURNACE_NO_PROGRESS": "1"}


def ptx_text(columns: int = 24, rows: int = 20, radius_m: float = 2.0) -> str:
    """A scan of a vertical cylinder seen from its axis (scanner at the origin, identity pose)."""
    head = f"{columns}\n{rows}\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n"
    lines = []
    for c in range(columns):
        t = 2 * math.pi * c / columns
        for r in range(rows):
            z = -1.0 + 2.0 * r / (rows - 1)
            lines.append(f"{radius_m * math.cos(t):.6f} {radius_m * math.sin(t):.6f} {z:.6f} 0.5\n")
    return head + "".join(lines)


@pytest.fixture
def furnace(monkeypatch, capsys):
    """The ``furnace`` command run in this process: (exit code, stdout, stderr)."""
    monkeypatch.setenv("FURNACE_NO_PROGRESS", "1")

    def run(*args: object) -> tuple[int, str, str]:
        monkeypatch.setattr(sys, "argv", ["furnace", *map(str, args)])
        STATE["debug"] = False
        try:
            main()
            code = 0
        except SystemExit as exc:
            code = int(exc.code or 0)
        out, err = capsys.readouterr()
        return code, out, err

    return run


def one_error_line(err: str, *fragments: object) -> str:
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("error: "), err
    assert "Traceback" not in err
    for f in fragments:
        assert str(f) in lines[0], lines[0]
    return lines[0]


@pytest.fixture
def scan(tmp_path) -> Path:
    p = tmp_path / "scans" / "scan.ptx"
    p.parent.mkdir()
    p.write_text(ptx_text())
    return p


# --------------------------------------------------------------------------- ownership


def test_out_at_a_users_folder_is_refused_and_every_byte_kept(tmp_path, scan, furnace):
    home = user_folder(tmp_path / "home")
    before = tree_digest(tmp_path)
    for extra in ((), ("--force",)):
        code, _, err = furnace("ingest", scan, "--out", home, "--scheduler", "sync", *extra)
        assert code == 2
        one_error_line(err, home, "not a furnace store")
        assert tree_digest(tmp_path) == before


def test_a_good_run_and_force_beside_a_users_files_touch_none_of_them(tmp_path, scan, furnace):
    home = user_folder(tmp_path / "home")
    before = tree_digest(home)
    out = home / "s.zarr"
    code, _, err = furnace("ingest", scan, "--out", out, "--scheduler", "sync")
    assert code == 0, err
    assert (out / MARKER).exists()
    (out / "my-notes.txt").write_text("mine")
    code, _, err = furnace("ingest", scan, "--out", out, "--scheduler", "sync", "--force")
    assert code == 0, err
    assert (out / "my-notes.txt").read_text() == "mine"
    shutil.rmtree(out)
    assert tree_digest(home) == before


def test_a_bad_scan_leaves_the_users_empty_folder_and_its_siblings(tmp_path, furnace):
    home = user_folder(tmp_path / "home")
    bad = tmp_path / "bad.ptx"
    bad.write_text(ptx_text()[:-40])
    before = tree_digest(tmp_path)
    code, _, err = furnace("ingest", bad, "--out", home / "empty-sub", "--scheduler", "sync")
    assert code == 2
    one_error_line(err, bad, "truncated")
    assert tree_digest(tmp_path) == before  # the empty folder is there, and empty
    code, _, err = furnace("ingest", bad, "--out", home / "new.zarr", "--scheduler", "sync")
    assert code == 2
    assert tree_digest(tmp_path) == before  # the store the run made is gone, nothing else


def _stages(store: Path) -> dict:
    try:
        return json.loads((store / "zarr.json").read_text())["attributes"]["stages"]
    except (OSError, ValueError, KeyError):
        return {}


@pytest.mark.slow
def test_kill_9_mid_run_leaves_the_users_files_and_the_rerun_finishes(tmp_path):
    """The job is killed while a stage runs (its store exists, no stage after the ingest is
    complete), then run again to the end: the user's folder is untouched throughout."""
    from furnace_wall.pipeline.simulate import write_simulation

    home = user_folder(tmp_path / "home")
    files = write_simulation(home / "sim", preset="paper-small", seed=2, points=20_000)
    before = tree_digest(home)
    out = home / "k.zarr"
    cmd = [sys.executable, "-m", "furnace_wall.pipeline.cli", "run", str(files.job), "--out",
           str(out), "--scheduler", "sync"]
    # a slow fit stage (one thread, the work is the same) leaves time to kill the job in it
    proc = subprocess.Popen(cmd, env={**ENV, "NUMBA_NUM_THREADS": "1"},
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and "ingest" not in _stages(out) \
            and proc.poll() is None:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    stages = _stages(out)
    assert proc.returncode == -signal.SIGKILL
    assert "ingest" in stages and "regions" not in stages, stages  # killed mid-run
    assert (out / MARKER).exists()
    after_kill = {p: tree_digest(home / p) if (home / p).is_dir() else (home / p).read_bytes()
                  for p in os.listdir(home) if p != "k.zarr"}
    res = subprocess.run(cmd, env=ENV, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    assert set(_stages(out)) == {"ingest", "sections", "fit", "raster", "regions"}
    assert after_kill == {p: tree_digest(home / p) if (home / p).is_dir()
                          else (home / p).read_bytes() for p in os.listdir(home) if p != "k.zarr"}
    shutil.rmtree(out)
    assert tree_digest(home) == before


# --------------------------------------------------------------------------- inputs


@pytest.mark.parametrize("how", ["same-path", "symlink", "copy", "dot-path"])
def test_a_scan_given_twice_is_refused_naming_both(tmp_path, scan, furnace, how):
    if how == "same-path":
        other = scan
    elif how == "symlink":
        other = tmp_path / "link.ptx"
        other.symlink_to(scan)
    elif how == "copy":
        other = tmp_path / "copy.ptx"
        shutil.copyfile(scan, other)
    else:
        other = Path(f"{scan.parent}/../scans/./{scan.name}")
    out = tmp_path / "s.zarr"
    code, _, err = furnace("ingest", scan, other, "--out", out, "--scheduler", "sync")
    assert code == 2
    one_error_line(err, scan, other)
    assert not out.exists()


def test_different_scans_of_the_same_size_are_not_duplicates(tmp_path, scan, furnace):
    other = tmp_path / "other.ptx"
    text = scan.read_text()
    other.write_text(text.replace("0.5\n", "0.6\n", 1))  # one byte differs
    assert other.stat().st_size == scan.stat().st_size
    code, _, err = furnace("ingest", scan, other, "--out", tmp_path / "s.zarr",
                           "--scheduler", "sync")
    assert code == 0, err


def test_a_folder_given_as_a_scan_is_refused_before_a_store_exists(tmp_path, scan, furnace):
    out = tmp_path / "s.zarr"
    code, _, err = furnace("ingest", scan.parent, "--out", out, "--scheduler", "sync")
    assert code == 2
    one_error_line(err, scan.parent, "folder")
    assert not out.exists()


def test_out_at_a_file_or_under_a_file_is_refused(tmp_path, scan, furnace):
    f = tmp_path / "a-file"
    f.write_bytes(b"mine")
    for out in (f, f / "s.zarr", f / "deeper" / "s.zarr"):
        code, _, err = furnace("ingest", scan, "--out", out, "--scheduler", "sync")
        assert code == 2
        one_error_line(err, out)
    assert f.read_bytes() == b"mine"


def test_out_in_a_folder_without_write_permission_is_refused(tmp_path, scan, furnace):
    src, ro = tmp_path / "ro-src", tmp_path / "ro"
    src.mkdir()
    ro.mkdir()
    try:
        subprocess.run(["mount", "--bind", "-o", "ro", str(src), str(ro)], check=True,
                       capture_output=True)
    except (OSError, subprocess.CalledProcessError) as exc:
        pytest.skip(f"cannot make a read-only bind mount here: {exc}")
    try:
        if os.access(ro, os.W_OK):
            pytest.skip("the bind mount is not read-only here")
        code, _, err = furnace("ingest", scan, "--out", ro / "s.zarr", "--scheduler", "sync")
        assert code == 2
        one_error_line(err, ro / "s.zarr", "permission")
    finally:
        subprocess.run(["umount", str(ro)], check=False)


# --------------------------------------------------------------------------- batch


def _manifest(tmp_path: Path, stores: list[str], *, summary: str | None = "summary.json",
              missing_job: bool = False) -> Path:
    lines = []
    if summary is not None:
        lines += ["[batch]", f'summary = "{summary}"', ""]
    for i, store in enumerate(stores):
        d = tmp_path / f"bf{i}"
        (d / "scans").mkdir(parents=True, exist_ok=True)
        (d / "scans" / "s.ptx").write_text(ptx_text(columns=20 + i))
        if not (missing_job and i == len(stores) - 1):
            (d / "job.toml").write_text(f'[job]\nscans = ["scans/s.ptx"]\nstore = "{store}"\n')
        lines += ["[[furnace]]", f'job = "bf{i}/job.toml"', ""]
    m = tmp_path / "manifest.toml"
    m.write_text("\n".join(lines))
    return m


def _no_store_started(tmp_path: Path) -> bool:
    return not any(p.name == MARKER for p in tmp_path.rglob(MARKER))


def test_a_batch_whose_furnaces_write_the_same_store_is_refused_before_any_starts(
        tmp_path, furnace):
    shared = tmp_path / "shared.zarr"
    # the same store spelt two ways: absolute, and relative with a detour
    m = _manifest(tmp_path, [str(shared), "../bf0/../shared.zarr/"])
    code, _, err = furnace("batch", m, "--scheduler", "sync")
    assert code == 2
    one_error_line(err, m, "both write the store")
    assert _no_store_started(tmp_path) and not shared.exists()


def test_a_batch_with_a_missing_job_file_is_refused_before_any_starts(tmp_path, furnace):
    m = _manifest(tmp_path, ["a.zarr", "b.zarr"], missing_job=True)
    code, _, err = furnace("batch", m, "--scheduler", "sync")
    assert code == 2
    one_error_line(err, m, "bf1/job.toml", "no such job file")
    assert _no_store_started(tmp_path)


@pytest.mark.parametrize("where", ["under-file", "folder", "foreign-file"])
def test_a_batch_whose_summary_cannot_be_written_is_refused_before_any_starts(
        tmp_path, furnace, where):
    blocker = tmp_path / "blocker"
    if where == "under-file":
        blocker.write_text("mine")
        summary = "blocker/summary.json"
    elif where == "folder":
        (blocker / "x").mkdir(parents=True)
        summary = "blocker"
    else:
        blocker.write_text("my own notes, not a summary")
        summary = "blocker"
    m = _manifest(tmp_path, ["a.zarr"], summary=None)
    for args in (("--summary", tmp_path / summary),):
        code, _, err = furnace("batch", m, "--scheduler", "sync", *args)
        assert code == 2
        one_error_line(err, "summary")
    assert _no_store_started(tmp_path)
    if where != "folder":
        assert blocker.read_text() in ("mine", "my own notes, not a summary")


# --------------------------------------------------------------------------- stores and truth


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished store of a small simulated furnace and its truth file."""
    from furnace_wall.pipeline.config import load_job
    from furnace_wall.pipeline.job import run_job
    from furnace_wall.pipeline.runner import Runner
    from furnace_wall.pipeline.simulate import write_simulation

    out = tmp_path_factory.mktemp("finished")
    files = write_simulation(out, preset="paper-small", seed=4, points=20_000)
    cfg = load_job(str(files.job), env={})
    with Runner("sync") as runner:
        run_job(cfg, runner)
    return Path(cfg.store), files


def _broken(finished, tmp_path, how: str) -> Path:
    store, _ = finished
    copy = tmp_path / "broken.zarr"
    shutil.copytree(store, copy)
    root = copy / "zarr.json"
    if how == "cut-zarr-json":
        root.write_bytes(root.read_bytes()[: len(root.read_bytes()) // 2])
    elif how == "empty-zarr-json":
        root.write_bytes(b"")
    elif how == "no-zarr-json":
        root.unlink()
    elif how == "no-map-array":
        shutil.rmtree(copy / "maps" / "nominal" / "0" / "difference")
    elif how == "no-points":
        shutil.rmtree(copy / "points" / "0")
    elif how == "cut-map-metadata":
        meta = copy / "maps" / "nominal" / "0" / "difference" / "zarr.json"
        meta.write_bytes(meta.read_bytes()[:40])
    return copy


BROKEN = ["cut-zarr-json", "empty-zarr-json", "no-zarr-json", "no-map-array", "no-points",
          "cut-map-metadata"]


@pytest.mark.parametrize("how", BROKEN)
@pytest.mark.parametrize("command", ["info", "regions", "evaluate", "run"])
def test_a_corrupt_store_is_one_line_for_every_command(finished, tmp_path, furnace, how,
                                                       command):
    copy = _broken(finished, tmp_path, how)
    before = tree_digest(copy)
    _, files = finished
    if command == "info":
        args = ("info", copy)
    elif command == "regions":
        args = ("regions", copy, "--min-depth", "0.03", "--scheduler", "sync")
    elif command == "evaluate":
        args = ("evaluate", copy, "--truth", files.truth)
    else:
        args = ("run", files.job, "--out", copy, "--scheduler", "sync")
    code, out, err = furnace(*args)
    assert code == 2, (out, err)
    one_error_line(err, copy)
    assert tree_digest(copy) == before  # nothing written, nothing removed


def _bad_truth(tmp_path: Path, truth: Path, how: str) -> Path:
    bad = tmp_path / "truth-bad.json"
    if how == "binary":
        bad.write_bytes(b"\x89PNG\r\n\x1a\n\x00\xff\xfe" * 20)
    elif how == "folder":
        bad.mkdir()
    elif how in ("patch-no-kind", "segment-no-type", "patch-not-object", "axis-short"):
        t = json.loads(truth.read_text())
        if how == "patch-no-kind":
            del t["patches"][1]["kind"]
        elif how == "segment-no-type":
            del t["segments"][0]["type"]
        elif how == "patch-not-object":
            t["patches"][0] = 3
        else:
            t["axis"]["point"] = [0.0]
        bad.write_text(json.dumps(t))
    elif how == "list":
        bad.write_text("[1, 2]")
    return bad


@pytest.mark.parametrize("how", ["binary", "folder", "patch-no-kind", "segment-no-type",
                                 "patch-not-object", "axis-short", "list"])
def test_evaluate_with_a_bad_truth_file_is_one_line(finished, tmp_path, furnace, how):
    store, files = finished
    bad = _bad_truth(tmp_path, files.truth, how)
    code, _, err = furnace("evaluate", store, "--truth", bad)
    assert code == 2
    line = one_error_line(err, bad)
    if how == "patch-no-kind":
        assert "patches[1]" in line and "kind" in line
    if how == "segment-no-type":
        assert "segments[0]" in line and "type" in line


@pytest.mark.parametrize("depth", ["inf", "nan", "-0.05", "0", "-inf"])
def test_regions_refuses_a_depth_that_is_not_one(finished, furnace, depth):
    store, _ = finished
    code, out, err = furnace("regions", store, "--min-depth", depth, "--scheduler", "sync")
    assert code == 2
    one_error_line(err, "--min-depth", depth.lstrip("-") if "inf" in depth else "")
    assert out == ""


def test_the_store_is_still_good_for_every_command(finished, furnace):
    """The checks above refuse only what is broken: the finished store passes them all."""
    store, files = finished
    for args in (("info", store), ("regions", store, "--min-depth", "0.03", "--scheduler", "sync"),
                 ("evaluate", store, "--truth", files.truth)):
        code, out, err = furnace(*args)
        assert code == 0, err
        assert out.strip()


def test_debug_shows_the_traceback(tmp_path, scan):
    res = subprocess.run([sys.executable, "-m", "furnace_wall.pipeline.cli", "--debug", "ingest",
                          str(scan.parent), "--out", str(tmp_path / "s.zarr"), "--scheduler",
                          "sync"], capture_output=True, text=True, env=ENV, timeout=300)
    assert res.returncode != 0
    assert "Traceback" in res.stderr and "is a folder" in res.stderr


# --------------------------------------------------------------------------- disk full


def _tree_bytes(root: Path) -> int:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file())


@pytest.fixture
def small_fs(finished, tmp_path):
    """A tmpfs of half the finished store's size (needs root and mount(8))."""
    store, _ = finished
    size_kb = max(256, _tree_bytes(store) // 2048)
    mnt = tmp_path / "small-fs"
    mnt.mkdir()
    try:
        subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_kb}k", "tmpfs", str(mnt)],
                       check=True, capture_output=True)
    except (OSError, subprocess.CalledProcessError) as exc:
        pytest.skip(f"cannot mount a tmpfs here (needs root): {exc}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", str(mnt)], check=False)


def test_a_full_disk_stops_with_one_line_and_the_same_command_resumes_to_the_same_map(
        finished, small_fs, furnace):
    import numpy as np

    from furnace_wall.storage.store import FurnaceStore

    store, files = finished
    out = small_fs / "s.zarr"
    args = ("run", files.job, "--out", out, "--scheduler", "sync")
    code, _, err = furnace(*args)
    assert code == 1
    one_error_line(err, out, "no space left")
    stages = _stages(out)
    assert "regions" not in stages  # not marked complete
    assert (out / MARKER).exists()  # kept for the resume
    subprocess.run(["mount", "-o", "remount,size=64m", str(small_fs)], check=True)
    code, _, err = furnace(*args)
    assert code == 0, err
    got, want = FurnaceStore.open(str(out)), FurnaceStore.open(str(store))
    assert set(got.stages()) == set(want.stages())
    a = np.asarray(got.root["maps/nominal/0/difference"][:])
    b = np.asarray(want.root["maps/nominal/0/difference"][:])
    assert a.tobytes() == b.tobytes()
    assert got.attrs["segments"] == want.attrs["segments"]


def test_a_scan_inside_the_store_is_refused(tmp_path, scan, furnace):
    out = tmp_path / "s.zarr"
    code, _, err = furnace("ingest", scan, "--out", out, "--scheduler", "sync")
    assert code == 0, err
    inside = out / "scan.ptx"
    shutil.copyfile(scan, inside)
    code, _, err = furnace("ingest", inside, "--out", out, "--scheduler", "sync", "--force")
    assert code == 2
    one_error_line(err, inside, "inside the store")
    assert inside.read_bytes() == scan.read_bytes()


def test_simulate_writes_only_into_a_new_empty_or_simulated_folder(tmp_path, furnace):
    home = user_folder(tmp_path / "home")
    before = tree_digest(tmp_path)
    for out in (home, home / "keep.txt", home / "keep.txt" / "x"):
        code, _, err = furnace("simulate", out, "--preset", "paper-small", "--points", 5000)
        assert code == 2
        one_error_line(err, out)
    assert tree_digest(tmp_path) == before
    out = home / "empty-sub"
    for _ in range(2):  # a new (empty) folder, then its own simulation again
        code, _, err = furnace("simulate", out, "--preset", "paper-small", "--points", 5000)
        assert code == 0, err
    assert (out / "truth.json").exists()


def test_regions_output_that_cannot_be_written_is_one_line(finished, tmp_path, furnace):
    store, _ = finished
    folder = tmp_path / "a-folder"
    (folder / "x").mkdir(parents=True)
    afile = tmp_path / "a-file"
    afile.write_text("mine")
    for output in (folder, afile / "t.csv"):
        code, out, err = furnace("regions", store, "--output", output)
        assert code == 2
        one_error_line(err, output, "cannot write")
    assert afile.read_text() == "mine" and (folder / "x").is_dir()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file", "a-folder"]
    good = tmp_path / "t.csv"
    code, _, err = furnace("regions", store, "--output", good)
    assert code == 0, err
    assert good.read_text().startswith("id,")
