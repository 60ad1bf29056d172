"""Fuzzing the inputs: mutated PTX files, job files, manifests and truth files.

For each mutated file, the service either gives what a naive reader written here gives, or
raises a ``FurnaceError`` naming the file (and, for text, the line): never another exception,
and never a store left behind. The indexed read and the linked read (the cluster's read without
an index pass) give the same answer for the same bytes. The example budget is fixed and the
examples are derived from the test (``derandomize``), so every run tries the same files.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from furnace_wall.pipeline.stages import ingest as ingest_stage
from furnace_wall.storage import ptx
from furnace_wall.storage.errors import FurnaceError, PTXFormatError
from furnace_wall.storage.ptx import TextAfterScan
from furnace_wall.storage.ptxchecks import MAX_GRID_COUNT, MAX_SCAN_POINTS

FUZZ = settings(max_examples=120, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])

# --------------------------------------------------------------------------- the oracle


class NaiveBad(Exception):
    """The naive reader refuses the file."""


_NUMBER = re.compile(rb"[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")
_WORDS = {b"nan", b"inf", b"infinity"}
_WS = b" \t\r"


def _value(tok: bytes) -> float:
    if _NUMBER.fullmatch(tok):
        return float(tok)
    bare = tok.lstrip(b"+-").lower()
    if bare in _WORDS:
        return float(tok.decode())
    raise NaiveBad(f"not a number: {tok!r}")


def _tokens(line: bytes, *, ascii_only: bool) -> list[bytes]:
    for c in line:
        if (c < 32 and c not in (9, 13)) or c == 127 or (ascii_only and c >= 128):
            raise NaiveBad("binary")
    return [t for t in re.split(rb"[ \t\r]+", line) if t]


def _numbers(line: bytes, count: int) -> list[float]:
    vals = [_value(t) for t in _tokens(line, ascii_only=True)]
    if len(vals) != count or not all(math.isfinite(v) for v in vals):
        raise NaiveBad("header numbers")
    return vals


def _count(line: bytes) -> int:
    t = line.strip(_WS)
    if not re.fullmatch(rb"\+?[0-9]+", t) or int(t) <= 0 or int(t) > MAX_GRID_COUNT:
        raise NaiveBad("count")
    return int(t)


def naive_ptx(data: bytes) -> list[dict]:
    """Every scan of a PTX file, by the documented rules, in plain Python: a UTF-8 BOM at the
    start, blank lines before a header and whitespace at the end are skipped; CR is
    whitespace; ``0 0 0`` is a missing return. Raises NaiveBad for anything else."""
    if data.startswith(b"\xef\xbb\xbf"):
        data = data[3:]
    lines = data.split(b"\n")
    if data.endswith(b"\n"):
        lines.pop()  # the empty piece after the last LF
    scans, i = [], 0
    while True:
        while i < len(lines) and not lines[i].strip(_WS):
            i += 1
        if i == len(lines):
            break
        if len(lines) - i < 11:
            raise NaiveBad("short header")
        head = lines[i:i + 10]
        for ln in head:
            _tokens(ln, ascii_only=True)  # header lines are ASCII text
        cols, rows = _count(head[0]), _count(head[1])
        if cols * rows > MAX_SCAN_POINTS:
            raise NaiveBad("too many points")
        for k in range(2, 6):
            _numbers(head[k], 3)
        m = np.array([_numbers(head[6 + r], 4) for r in range(4)])
        body = lines[i + 10:i + 10 + cols * rows]
        if len(body) < cols * rows:
            raise NaiveBad("truncated")
        n_values = None
        xyz, inten, rgb = [], [], []
        for ln in body:
            v = [_value(t) for t in _tokens(ln, ascii_only=False)]
            if n_values is None:
                n_values = len(v)
            if len(v) not in (4, 7) or len(v) != n_values:
                raise NaiveBad("value count")
            if not all(math.isfinite(x) for x in v[:4]):
                raise NaiveBad("not finite")
            if len(v) == 7 and not all(0.0 <= c <= 255.0 for c in v[4:]):
                raise NaiveBad("colour")
            if v[0] == v[1] == v[2] == 0.0:
                xyz.append([math.nan] * 3)
                inten.append(math.nan)
            else:
                xyz.append([v[0] * m[0, j] + v[1] * m[1, j] + v[2] * m[2, j] + m[3, j]
                            for j in range(3)])
                inten.append(v[3])
            if len(v) == 7:  # a missing return has no colour
                rgb.append([0, 0, 0] if v[0] == v[1] == v[2] == 0.0 else
                           [int(round(c)) for c in v[4:]])
        scans.append({"columns": cols, "rows": rows, "xyz": np.array(xyz).reshape(cols, rows, 3),
                      "intensity": np.array(inten, dtype=np.float32).reshape(cols, rows),
                      "rgb": np.array(rgb).reshape(cols, rows, 3) if rgb else None})
        i += 10 + cols * rows
    if not scans:
        raise NaiveBad("no scan")
    return scans


# --------------------------------------------------------------------------- the two reads

CHUNK_POINTS = 7  # several chunks a scan, as a real job has several per file


def _error(exc: PTXFormatError) -> tuple:
    return ("error", exc.path, exc.line, exc.message.split(" (stage ingest:")[0])


def indexed_read(path: str) -> tuple:
    """The index pass, then every chunk read (the pipeline's indexed ingest, in order)."""
    try:
        headers = ptx.index_ptx(path, 1)
        out = []
        for h in headers:
            h = ingest_stage.regroup(h, CHUNK_POINTS)
            parts = [ptx.read_columns(h, *h.chunk_columns_range(c), h.chunk_offsets[c],
                                      h.chunk_offsets[c + 1]) for c in range(h.n_chunks)]
            out.append(_joined(parts))
        return ("ok", out)
    except PTXFormatError as exc:
        return _error(exc)


def _joined(parts: list) -> dict:
    return {"xyz": np.concatenate([p.xyz for p in parts]),
            "intensity": np.concatenate([p.intensity for p in parts]),
            "rgb": None if parts[0].rgb is None else np.concatenate([p.rgb for p in parts])}


def linked_read(path: str) -> tuple:
    """The cluster's read without an index (``ingest._run_linked``): the probe, then each chunk
    from where the one before ended; back to the indexed read where the job goes back to it
    (text after the scan, bad input, or a file that does not look like one scan)."""
    try:
        probe = ptx.probe_ptx(path, ptx.PROBE_BYTES)
    except PTXFormatError as exc:
        return _error(exc)
    if not probe.one_scan_likely():
        return indexed_read(path)
    h = ingest_stage._unindexed(probe.header, CHUNK_POINTS)
    start, parts = h.chunk_offsets[0], []
    try:
        for c in range(h.n_chunks):
            c0, c1 = h.chunk_columns_range(c)
            part, found = ptx.read_columns_from(h, c0, c1, start, to_end=c1 == h.columns)
            parts.append(part)
            start = found[c1]
    except (TextAfterScan, PTXFormatError):
        return indexed_read(path)
    return ("ok", [_joined(parts)])


# --------------------------------------------------------------------------- mutations

MATRIX = ("0 1 0 0\n-1 0 0 0\n0 0 1 0\n10.5 -20.25 3 1\n")


def valid_ptx(columns: int, rows: int, colours: bool, seed: int) -> bytes:
    rng = np.random.default_rng(seed)
    head = f"{columns}\n{rows}\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n{MATRIX}"
    lines = []
    for _ in range(columns * rows):
        if rng.random() < 0.1:
            v = "0 0 0 0.5"
        else:
            x, y, z = rng.uniform(-5, 5, 3)
            v = f"{x:.6f} {y:.6f} {z:.6f} {rng.uniform(0, 1):.4f}"
        if colours:
            v += " " + " ".join(str(int(c)) for c in rng.integers(0, 256, 3))
        lines.append(v + "\n")
    return (head + "".join(lines)).encode()


NUMBERS = [b"nan", b"inf", b"-inf", b"1e309", b"1e300", b"-1e300", b"0", b"-0.0", b"256",
           b"1.5.5", b"x", b"", b"99999999999", str(MAX_GRID_COUNT + 1).encode()]


@st.composite
def mutated_ptx(draw) -> bytes:
    columns = draw(st.integers(1, 4))
    rows = draw(st.integers(1, 4))
    data = valid_ptx(columns, rows, draw(st.booleans()), draw(st.integers(0, 3)))
    if draw(st.booleans()):
        data += valid_ptx(draw(st.integers(1, 3)), draw(st.integers(1, 3)), False, 9)
    for _ in range(draw(st.integers(1, 2))):
        kind = draw(st.sampled_from(["cut", "swap", "double", "blank", "drop", "number",
                                     "binary", "bom", "crlf", "count"]))
        lines = data.split(b"\n")
        i = draw(st.integers(0, len(lines) - 1))
        j = draw(st.integers(0, len(lines) - 1))
        if kind == "cut":
            data = data[:draw(st.integers(0, len(data)))]
            continue
        if kind == "swap":
            lines[i], lines[j] = lines[j], lines[i]
        elif kind == "double":
            lines.insert(i, lines[i])
        elif kind == "blank":
            lines.insert(i, draw(st.sampled_from([b"", b"  ", b"\r", b"\t "])))
        elif kind == "drop":
            del lines[i]
        elif kind == "number":
            toks = lines[i].split(b" ")
            toks[draw(st.integers(0, len(toks) - 1))] = draw(st.sampled_from(NUMBERS))
            lines[i] = b" ".join(toks)
        elif kind == "binary":
            at = draw(st.integers(0, len(lines[i])))
            junk = draw(st.binary(min_size=1, max_size=3))
            lines[i] = lines[i][:at] + junk + lines[i][at:]
        elif kind == "bom":
            lines[0] = b"\xef\xbb\xbf" + lines[0]
        elif kind == "crlf":
            lines = [ln + b"\r" if draw(st.booleans()) else ln for ln in lines]
        elif kind == "count":
            lines[draw(st.integers(0, 1))] = draw(st.sampled_from(
                [b"0", b"-3", b"99999999999", str(MAX_GRID_COUNT + 1).encode(),
                 str(MAX_GRID_COUNT).encode(), b"18446744073709551617"]))
        data = b"\n".join(lines)
    return data


def _same_points(got: dict, want: dict) -> None:
    assert got["xyz"].shape == want["xyz"].shape
    np.testing.assert_array_equal(np.isnan(got["xyz"]), np.isnan(want["xyz"]))
    np.testing.assert_allclose(got["xyz"], want["xyz"], rtol=0, atol=1e-9)
    np.testing.assert_array_equal(got["intensity"], want["intensity"])
    if want["rgb"] is None:
        assert got["rgb"] is None
    else:
        np.testing.assert_array_equal(got["rgb"], want["rgb"])


@FUZZ
@given(data=mutated_ptx())
def test_a_mutated_ptx_reads_as_the_oracle_or_fails_at_a_line(tmp_path_factory, data):
    path = str(tmp_path_factory.mktemp("fuzz") / "m.ptx")
    Path(path).write_bytes(data)
    try:
        want = naive_ptx(data)
    except NaiveBad:
        want = None
    got = indexed_read(path)
    linked = linked_read(path)
    if got[0] == "error":
        assert linked == got  # the same answer for the same bytes
    if got[0] == "ok":
        assert want is not None, "the service read a file the documented rules refuse"
        assert linked[0] == "ok" and len(got[1]) == len(linked[1]) == len(want)
        for g, lk, w in zip(got[1], linked[1], want, strict=True):
            _same_points(g, w)
            _same_points(lk, w)
    else:
        _, where, line, message = got
        assert want is None, f"the service refused a valid file: {message}"
        assert where == path and message
        empty = not data.strip(b" \t\r\n") or data.strip(b" \t\r\n") == b"\xef\xbb\xbf"
        assert line is not None or empty, message
        if line is not None:
            assert 1 <= line <= data.count(b"\n") + 1


@settings(FUZZ, max_examples=30)
@given(columns=st.integers(1, 5), rows=st.integers(1, 5), colours=st.booleans(),
       seed=st.integers(0, 100), crlf=st.booleans())
def test_a_valid_ptx_reads_as_the_oracle_both_ways(tmp_path_factory, columns, rows, colours,
                                                   seed, crlf):
    data = valid_ptx(columns, rows, colours, seed)
    if crlf:
        data = data.replace(b"\n", b"\r\n")
    path = str(tmp_path_factory.mktemp("valid") / "v.ptx")
    Path(path).write_bytes(data)
    want = naive_ptx(data)
    for got in (indexed_read(path), linked_read(path)):
        assert got[0] == "ok", got
        for g, w in zip(got[1], want, strict=True):
            _same_points(g, w)


def test_the_two_reads_agree_on_a_blank_line_among_the_points(tmp_path):
    data = valid_ptx(3, 2, False, 0).split(b"\n")
    data.insert(12, b"")
    path = tmp_path / "blank.ptx"
    path.write_bytes(b"\n".join(data))
    want = ("error", str(path), 13, "line has 0 values, expected 4 or 7")
    assert indexed_read(str(path)) == want
    assert linked_read(str(path)) == want


# --------------------------------------------------------------------------- through the job


@pytest.fixture(scope="module")
def sync_runner():
    from furnace_wall.pipeline.runner import Runner

    with Runner("sync") as runner:
        yield runner


@settings(FUZZ, max_examples=40)
@given(data=mutated_ptx())
def test_a_job_on_a_mutated_ptx_ingests_or_fails_leaving_no_store(tmp_path_factory,
                                                                  sync_runner, data):
    from furnace_wall.pipeline.config import config_from_scans
    from furnace_wall.pipeline.job import run_job
    from furnace_wall.storage.store import FurnaceStore

    folder = tmp_path_factory.mktemp("job")
    path = folder / "m.ptx"
    path.write_bytes(data)
    cfg = config_from_scans([str(path)], str(folder / "s.zarr"), env={})
    cfg = cfg.replace(ingest=dataclasses.replace(cfg.ingest, chunk_points=1000))
    expect = indexed_read(str(path))
    try:
        run_job(cfg, sync_runner, until="ingest")
    except FurnaceError as exc:
        assert expect[0] == "error"
        assert isinstance(exc, PTXFormatError) and _error(exc) == expect  # noqa: PT017 - either outcome
        assert not (folder / "s.zarr").exists()
        return
    assert expect[0] == "ok", expect
    store = FurnaceStore.open(cfg.store)
    assert store.points.count() == len(expect[1])
    for k, want in enumerate(expect[1]):
        n = store.points.shape(k)[0]
        np.testing.assert_array_equal(np.isnan(store.points.read_xyz(k, 0, n)),
                                      np.isnan(want["xyz"]))


# --------------------------------------------------------------------------- text inputs

JOB = ('[job]\nname = "bf"\nscans = ["a.ptx"]\nstore = "bf.zarr"\nmethods = ["nominal"]\n'
       'seed = 1\n\n[sections]\ninterval_m = 0.05\n\n[raster]\nchunk = 256\n')
MANIFEST = ('[batch]\nsummary = "summary.json"\nconcurrency = 2\n\n[[furnace]]\njob = "a/job.toml"'
            '\nname = "a"\n\n[[furnace]]\njob = "b/job.toml"\n')


@st.composite
def mutated_text(draw, base: str) -> bytes:
    data = base.encode()
    kind = draw(st.sampled_from(["cut", "byte", "binary", "bom", "crlf", "double", "swap",
                                 "value"]))
    lines = data.split(b"\n")
    i = draw(st.integers(0, len(lines) - 1))
    j = draw(st.integers(0, len(lines) - 1))
    if kind == "cut":
        return data[:draw(st.integers(0, len(data)))]
    if kind == "byte":
        at = draw(st.integers(0, max(0, len(data) - 1)))
        return data[:at] + bytes([draw(st.integers(0, 255))]) + data[at + 1:]
    if kind == "binary":
        at = draw(st.integers(0, len(data)))
        return data[:at] + draw(st.binary(min_size=1, max_size=8)) + data[at:]
    if kind == "bom":
        return b"\xef\xbb\xbf" + data
    if kind == "crlf":
        return b"\n".join(ln + b"\r" if draw(st.booleans()) else ln for ln in lines)
    if kind == "double":
        lines.insert(i, lines[i])
    elif kind == "swap":
        lines[i], lines[j] = lines[j], lines[i]
    else:
        if b"=" in lines[i]:
            key = lines[i].split(b"=")[0]
            lines[i] = key + b"= " + draw(st.sampled_from(
                [b"nan", b"inf", b"-1", b"0", b"1e400", b'"x"', b"[]", b"{}", b"true",
                 b"99999999999999999999"]))
    return b"\n".join(lines)


@FUZZ
@given(data=mutated_text(JOB))
def test_a_mutated_job_file_loads_or_names_the_file(tmp_path_factory, data):
    from furnace_wall.pipeline.config import JobConfig, load_job

    path = tmp_path_factory.mktemp("job") / "job.toml"
    path.write_bytes(data)
    try:
        cfg = load_job(str(path), env={})
    except FurnaceError as exc:
        assert str(exc).startswith(f"{path}"), exc  # noqa: PT017
        return
    assert isinstance(cfg, JobConfig)
    floats = [v for t in (cfg.sections, cfg.circles, cfg.raster, cfg.surfaces, cfg.regions)
              for v in dataclasses.astuple(t) if isinstance(v, float)]
    assert all(math.isfinite(v) for v in floats)


@FUZZ
@given(data=mutated_text(MANIFEST))
def test_a_mutated_manifest_loads_or_names_the_file(tmp_path_factory, data):
    from furnace_wall.pipeline.batch import Manifest, load_manifest

    path = tmp_path_factory.mktemp("manifest") / "m.toml"
    path.write_bytes(data)
    try:
        m = load_manifest(str(path))
    except FurnaceError as exc:
        assert str(exc).startswith(f"{path}"), exc  # noqa: PT017
        return
    assert isinstance(m, Manifest) and m.items and m.concurrency >= 1


TRUTH = json.dumps({
    "preset": "paper-small",
    "axis": {"point": [0.0, 0.0, 0.0], "direction": [0.0, 0.0, 1.0]},
    "segments": [{"type": "cylinder", "z_min": 0.0, "z_max": 10.0, "radius": 1.59}],
    "distortion": {"terms": [{"amplitude_m": 0.1, "waves_theta": 1, "phase_theta_rad": 0.0,
                              "wavelength_z_m": 6.6, "phase_z_rad": 0.0}]},
    "patches": [{"id": 0, "sign": 1, "kind": "wearing", "theta_rad": 1.0, "z_m": 5.0,
                 "width_m": 0.5, "height_m": 0.5, "depth_m": 0.05}],
}, indent=1)


@FUZZ
@given(data=mutated_text(TRUTH))
def test_a_mutated_truth_file_loads_or_names_the_file_and_where(tmp_path_factory, data):
    from furnace_wall.pipeline.evaluate import load_truth

    path = tmp_path_factory.mktemp("truth") / "truth.json"
    path.write_bytes(data)
    try:
        truth = load_truth(str(path))
    except FurnaceError as exc:
        assert str(exc).startswith(f"{path}"), exc  # noqa: PT017
        return
    assert {"axis", "segments", "patches"} <= set(truth)
