"""Tests of PTX index, read and write: fixtures from other software, round trips, bad input."""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path

import fsspec
import numpy as np
import pytest

import furnace_wall.storage.ptx.read as ptx_read
from furnace_wall.storage.errors import PTXFormatError
from furnace_wall.storage.ptx import (
    PTXScan,
    ScanHeader,
    TextAfterScan,
    index_ptx,
    probe_ptx,
    read_chunk,
    read_columns,
    read_columns_from,
    read_scan,
    write_ptx,
)
from tests.helpers.fixtures import shared_fixture
from tests.helpers.ptxscans import random_scan


def _fixture(name: str) -> str:
    return str(shared_fixture("ptx-pdal", name))


# --------------------------------------------------------------------------- naive references


def _naive_read(path: str) -> list[dict]:
    """Every scan of a PTX file by plain Python: header values, line offsets, world points."""
    data = Path(path).read_bytes()
    starts = [0]
    for i, c in enumerate(data):
        if c == 10 and i + 1 < len(data):
            starts.append(i + 1)
    lines = data.decode().splitlines()
    scans = []
    k = 0
    while k < len(lines) and lines[k].strip():
        cols, rows = int(lines[k]), int(lines[k + 1])
        m = [[float(t) for t in lines[k + 6 + r].split()] for r in range(4)]
        pts = []
        for line in lines[k + 10:k + 10 + cols * rows]:
            v = [float(t) for t in line.split()]
            if v[0] == v[1] == v[2] == 0.0:
                pts.append([math.nan] * 3 + [math.nan] + ([0, 0, 0] if len(v) == 7 else []))
            else:
                w = [v[0] * m[0][j] + v[1] * m[1][j] + v[2] * m[2][j] + m[3][j] for j in range(3)]
                pts.append(w + [v[3]] + v[4:])
        scans.append({"columns": cols, "rows": rows, "matrix": m, "header_line": k + 1,
                      "points": np.array(pts, dtype=np.float64), "line_starts": starts,
                      "data_index": k + 10, "end": len(data) if k + 10 + cols * rows >= len(
                          starts) else starts[k + 10 + cols * rows]})
        k += 10 + cols * rows
    return scans


def _check_against_naive(path: str, headers: list[ScanHeader]) -> None:
    naive = _naive_read(path)
    assert len(headers) == len(naive)
    raw = Path(path).read_bytes()
    for h, n in zip(headers, naive, strict=True):
        assert (h.columns, h.rows, h.header_line) == (n["columns"], n["rows"], n["header_line"])
        assert h.data_line == h.header_line + 10
        np.testing.assert_array_equal(h.matrix_array(), n["matrix"])
        # offsets: the first line of every chunk, then just past the scan's last point line
        expected = [n["line_starts"][n["data_index"] + c0 * h.rows]
                    for c0 in range(0, h.columns, h.chunk_columns)]
        end = n["end"]
        if end < len(raw):
            assert raw[end - 1:end] == b"\n"
        assert list(h.chunk_offsets) == [*expected, end]
        got = read_scan(h)
        flat = got.xyz.reshape(-1, 3)
        np.testing.assert_allclose(flat, n["points"][:, :3], rtol=0, atol=1e-9)
        np.testing.assert_array_equal(np.isnan(flat), np.isnan(n["points"][:, :3]))
        np.testing.assert_array_equal(got.intensity.reshape(-1),
                                      n["points"][:, 3].astype(np.float32))
        if h.n_values == 7:
            np.testing.assert_array_equal(got.rgb.reshape(-1, 3), n["points"][:, 4:7])
        else:
            assert got.rgb is None


# --------------------------------------------------------------------------- fixtures


@pytest.mark.parametrize("name", ["complex-transform.ptx", "multiple-and-transform.ptx",
                                  "no-color.ptx"])
@pytest.mark.parametrize("chunk_columns", [1, 2, 3, 100])
def test_fixtures_match_the_readme_formula(name: str, chunk_columns: int) -> None:
    path = _fixture(name)
    headers = index_ptx(path, chunk_columns, block_bytes=64)
    _check_against_naive(path, headers)
    for h in headers:
        assert h.n_chunks == -(-h.columns // chunk_columns)
        for c in range(h.n_chunks):
            chunk = read_chunk(h, c)
            c0, c1 = h.chunk_columns_range(c)
            assert chunk.columns == (c0, c1)
            assert chunk.xyz.shape == (c1 - c0, h.rows, 3)
            np.testing.assert_array_equal(chunk.xyz, read_scan(h).xyz[c0:c1])


def test_multiple_and_transform_first_point() -> None:
    a, b = index_ptx(_fixture("multiple-and-transform.ptx"), 1)
    assert (a.index, b.index) == (0, 1)
    assert (a.columns, a.rows, b.columns, b.rows) == (2, 2, 4, 1)
    assert (a.header_line, b.header_line, b.data_line) == (1, 15, 25)
    assert a.scanner_position == (600000.0, 800000.0, 400.0)
    assert a.scanner_axes[2] == (0.0, 0.0, 2.0)
    first = read_scan(a).xyz[0, 0]
    np.testing.assert_allclose(first, [637012.24, 849028.31, 431.66], rtol=0, atol=1e-6)
    # the second scan is already in world coordinates: its first point is the same
    np.testing.assert_allclose(read_scan(b).xyz[0, 0], first, rtol=0, atol=1e-6)


def test_complex_transform_rgb_and_missing() -> None:
    (h,) = index_ptx(_fixture("complex-transform.ptx"), 1)
    assert (h.columns, h.rows, h.n_values) == (2, 6, 7)
    s = read_scan(h)
    missing = np.isnan(s.xyz[..., 0])
    # lines 1-4 and 9-12 are 0 0 0 0.5: column 0 rows 0-3, column 1 rows 2-5
    assert missing.tolist() == [[True] * 4 + [False] * 2, [False] * 2 + [True] * 4]
    assert np.isnan(s.intensity[missing]).all()
    assert np.isnan(s.xyz[missing]).all()
    assert (s.rgb[missing] == 0).all()
    assert s.rgb[0, 4].tolist() == [33, 38, 24]
    assert s.rgb[1, 1].tolist() == [31, 37, 23]
    m = h.matrix_array()
    p = np.array([-0.005630, 0.645218, -0.440506])
    np.testing.assert_allclose(s.xyz[0, 4], p @ m[:3, :3] + m[3, :3], rtol=0, atol=1e-12)


def test_no_trailing_newline() -> None:
    path = _fixture("no-color.ptx")
    assert not Path(path).read_bytes().endswith(b"\n")
    (h,) = index_ptx(path, 4, block_bytes=64)
    assert h.chunk_offsets[-1] == os.path.getsize(path)
    s = read_scan(h)
    assert s.xyz.shape == (15, 1, 3)
    np.testing.assert_allclose(s.xyz[14, 0], [635795.24, 849310.43, 426.61], rtol=0, atol=1e-9)
    assert s.intensity[14, 0] == np.float32(0.035645)


# --------------------------------------------------------------------------- round trips


@pytest.mark.parametrize(
    ("shapes", "rgb", "crlf", "chunk_columns", "block_bytes"),
    [
        ([(7, 5)], False, False, 3, 64),
        ([(7, 5)], True, True, 2, 64),
        ([(1, 1)], False, True, 1, 64),
        ([(5, 3), (4, 6), (1, 9)], True, False, 4, 100),
        ([(5, 3), (4, 6)], False, True, 1, 1 << 20),
        ([(40, 13)], False, False, 7, 257),
        ([(9, 2), (3, 3)], True, True, 100, 33),
    ],
)
def test_round_trip(tmp_path: Path, shapes, rgb: bool, crlf: bool, chunk_columns: int,
                    block_bytes: int) -> None:
    rng = np.random.default_rng(len(shapes) * 100 + chunk_columns + block_bytes)
    scans = [random_scan(rng, c, r, rgb) for c, r in shapes]
    path = str(tmp_path / "scan.ptx")
    write_ptx(path, scans, decimals=6, crlf=crlf)
    data = Path(path).read_bytes()
    assert (b"\r\n" in data) == crlf
    assert [p.name for p in tmp_path.iterdir()] == ["scan.ptx"]  # no temporary file left
    headers = index_ptx(path, chunk_columns, block_bytes=block_bytes)
    assert [h.index for h in headers] == list(range(len(scans)))
    _check_against_naive(path, headers)
    for h, s in zip(headers, scans, strict=True):
        assert (h.columns, h.rows) == s.xyz.shape[:2]
        assert h.n_values == (7 if rgb else 4)
        np.testing.assert_array_equal(h.matrix_array(), s.matrix)  # header numbers are exact
        np.testing.assert_array_equal(np.array(h.scanner_axes), s.scanner_axes)
        m = s.matrix
        rounded = np.round(s.xyz, 6)
        world = rounded @ m[:3, :3] + m[3, :3]
        for c in range(h.n_chunks):
            got = read_chunk(h, c)
            c0, c1 = got.columns
            np.testing.assert_allclose(got.xyz, world[c0:c1], rtol=0, atol=1e-8)
            np.testing.assert_allclose(got.xyz, (s.xyz @ m[:3, :3] + m[3, :3])[c0:c1], rtol=0,
                                       atol=1e-6)
            missing = np.isnan(s.xyz[c0:c1, :, 0])
            np.testing.assert_array_equal(np.isnan(got.xyz[..., 0]), missing)
            np.testing.assert_array_equal(np.isnan(got.intensity), missing)
            np.testing.assert_allclose(got.intensity[~missing], s.intensity[c0:c1][~missing],
                                       atol=1e-6)
            if rgb:
                np.testing.assert_array_equal(got.rgb[~missing], s.rgb[c0:c1][~missing])
                assert (got.rgb[missing] == 0).all()
    # the same input gives the same bytes
    write_ptx(path, scans, decimals=6, crlf=crlf)
    assert Path(path).read_bytes() == data


def test_writer_missing_return_text(tmp_path: Path) -> None:
    xyz = np.full((1, 2, 3), np.nan)
    xyz[0, 1] = [1.0, -2.0, 3.25]
    for rgb, tail in ((None, b""), (np.full((1, 2, 3), 7, np.uint8), b" 0 0 0")):
        path = tmp_path / "m.ptx"
        write_ptx(str(path), [PTXScan(xyz, np.full((1, 2), 0.75), np.eye(4), (0.0, 0.0, 0.0),
                                      np.eye(3), rgb)])
        lines = path.read_bytes().split(b"\n")
        assert lines[:10] == [b"1", b"2", b"0 0 0", b"1 0 0", b"0 1 0", b"0 0 1", b"1 0 0 0",
                              b"0 1 0 0", b"0 0 1 0", b"0 0 0 1"]
        assert lines[10] == b"0 0 0 0.500000" + tail
        assert lines[11] == b"1.000000 -2.000000 3.250000 0.750000" + (b" 7 7 7" if tail else b"")
        assert lines[12:] == [b""]


def test_write_failure_leaves_nothing(tmp_path: Path) -> None:
    xyz = np.ones((2, 2, 3))
    xyz[1, 1] = [1e-8, 0.0, 0.0]  # rounds to 0 0 0: would read back as missing
    path = tmp_path / "bad.ptx"
    with pytest.raises(ValueError, match="scan 1, column 1, row 1: point 3 .* rounds to 0 0 0"):
        write_ptx(str(path), [PTXScan(xyz, np.ones((2, 2)), np.eye(4), (0, 0, 0), np.eye(3))])
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(ValueError, match="intensity must be"):
        write_ptx(str(path), [PTXScan(xyz, np.ones((2, 3)), np.eye(4), (0, 0, 0), np.eye(3))])
    with pytest.raises(ValueError, match="at least one scan"):
        write_ptx(str(path), [])


def test_fsspec_urls(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    scan = random_scan(rng, 6, 4, True)
    url = "memory://ptx-test/one.ptx"
    write_ptx(url, [scan], crlf=True)
    fs = fsspec.filesystem("memory")
    assert fs.ls("/ptx-test", detail=False) == ["/ptx-test/one.ptx"]
    (h,) = index_ptx(url, 4, block_bytes=50)
    local = tmp_path / "one.ptx"
    local.write_bytes(fs.cat(url))
    (h2,) = index_ptx(f"file://{local}", 4)
    assert h.chunk_offsets == h2.chunk_offsets
    np.testing.assert_array_equal(read_chunk(h, 1).xyz, read_chunk(h2, 1).xyz)
    fs.rm("/ptx-test", recursive=True)


def test_header_api() -> None:
    (h,) = index_ptx(_fixture("no-color.ptx"), 4)
    assert h.n_chunks == 4
    assert h.chunk_columns_range(3) == (12, 15)
    assert [h.chunk_first_line(c) for c in range(4)] == [11, 15, 19, 23]
    with pytest.raises(IndexError):
        h.chunk_columns_range(4)
    with pytest.raises(IndexError):
        read_chunk(h, -1)
    with pytest.raises(ValueError, match="chunk_columns"):
        index_ptx(_fixture("no-color.ptx"), 0)


# --------------------------------------------------------------------------- bad input

HEADER = "3\n2\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n"
POINTS = "".join(f"{c}.5 {r}.25 1.0 0.5\n" for c in range(3) for r in range(2))
GOOD = HEADER + POINTS


def _write(tmp_path: Path, text: str | bytes, name: str = "bad.ptx") -> str:
    path = tmp_path / name
    path.write_bytes(text.encode() if isinstance(text, str) else text)
    return str(path)


def _index_error(path: str, **kw) -> PTXFormatError:
    with pytest.raises(PTXFormatError) as e:
        index_ptx(path, 2, **kw)
    assert path in str(e.value)
    return e.value


def _read_all(headers: list[ScanHeader]) -> None:
    for h in headers:
        for c in range(h.n_chunks):
            read_chunk(h, c)


def _read_error(path: str) -> PTXFormatError:
    headers = index_ptx(path, 2, block_bytes=64)
    with pytest.raises(PTXFormatError) as e:
        _read_all(headers)
    assert path in str(e.value)
    return e.value


def test_good_file_with_trailing_whitespace_and_blank_lines(tmp_path: Path) -> None:
    for tail in ("", "\n", "  \n\n\t\r\n  "):
        path = _write(tmp_path, GOOD + tail)
        (h,) = index_ptx(path, 2, block_bytes=64)
        assert h.chunk_offsets[-1] == len(GOOD)
        assert read_scan(h).xyz[2, 1].tolist() == [2.5, 1.25, 1.0]
    path = _write(tmp_path, b"\xef\xbb\xbf" + GOOD.encode())  # a UTF-8 byte-order mark
    (h,) = index_ptx(path, 2)
    assert h.chunk_offsets[0] == len(HEADER) + 3
    # blank lines before the next header are skipped; its line number is where it starts
    path = _write(tmp_path, GOOD + "\n\n" + GOOD)
    a, b = index_ptx(path, 2)
    assert b.header_line == 19
    assert b.data_line == 29


@pytest.mark.parametrize(
    ("text", "line", "message"),
    [
        ("   \n\n \r\n", None, "only whitespace"),
        ("abc\n" + GOOD[2:], 1, "expected the number of columns of scan 1 (a positive integer)"),
        ("0\n" + GOOD[2:], 1, "found '0'"),
        ("-3\n" + GOOD[2:], 1, "found '-3'"),
        ("3\n2.5\n" + GOOD[4:], 2, "expected the number of rows of scan 1 (a positive integer)"),
        ("3\n\n" + GOOD[4:], 2, "found an empty line"),
        (GOOD.replace("0 0 0\n1 0 0\n", "0 0\n1 0 0\n", 1), 3,
         "scanner position must have 3 numbers, found 2"),
        (GOOD.replace("0 1 0\n0 0 1\n", "0 1 0 7\n0 0 1\n", 1), 5,
         "scanner y axis must have 3 numbers, found 4"),
        (GOOD.replace("0 0 1 0\n", "0 0 1\n", 1), 9, "matrix row 3 must have 4 numbers, found 3"),
        (GOOD.replace("0 0 0 1\n", "0 0 x 1\n", 1), 10, "matrix row 4: 'x' is not a number"),
        (GOOD.replace("0 0 0 1\n", "0 0 nan 1\n", 1), 10, "not finite"),
        ("3\n2\n0 0 0\n1 0 0\n", 4,
         "header of scan 1 cut short by end of file: expected 10 header lines, found 4"),
        ("3\n2\n0 0 0\n1 0\x00 0\n" + GOOD[16:], 4, "binary data (byte 0x00) in the header"),
        ("\x89PNG\r\n\x1a\n\x00\x00", 1, "binary data"),
        (HEADER, 10, "scan 1 is truncated: expected 6 point lines, file ends after 0"),
        (HEADER + POINTS[:-40], 14,
         "scan 1 is truncated: expected 6 point lines, file ends after 4"),
        (HEADER + POINTS[:-20], 15,
         "scan 1 is truncated: expected 6 point lines, file ends after 5"),
        (GOOD + GOOD[:-1].rsplit("\n", 3)[0], 29,
         "scan 2 is truncated: expected 6 point lines, file ends after 3"),
        (GOOD + "3\n2\n", 18, "header of scan 2 cut short by end of file"),
        (GOOD + "1 2 3 4\n", 17, "columns of scan 2 (a positive integer) (or the end of the file)"),
        (GOOD + "garbage", 17, "found 'garbage'"),
        (HEADER + "1 2 3 4 5\n" + POINTS, 11, "line has 5 values, expected 4 or 7"),
    ],
)
def test_index_errors(tmp_path: Path, text: str, line: int | None, message: str) -> None:
    err = _index_error(_write(tmp_path, text), block_bytes=64)
    assert err.line == line
    assert message in err.message


def test_empty_file(tmp_path: Path) -> None:
    err = _index_error(_write(tmp_path, b""))
    assert err.line is None
    assert err.message == "file is empty"


@pytest.mark.parametrize(
    ("points", "line", "message"),
    [
        (POINTS.replace("2.5 0.25", "2.5 1.2.3", 1), 15, "'1.2.3' is not a number"),
        (POINTS.replace("1.5 1.25 1.0 0.5", "1.5 1.25 1.0 0.5 9", 1), 14,
         "line has 5 values, expected 4 or 7"),
        (POINTS.replace("1.5 1.25 1.0 0.5", "1.5 1.25 1.0 0.5 1 2 3", 1), 14,
         "line has 7 values, expected 4 as on the scan's first point line"),
        (POINTS.replace("2.5 1.25 1.0 0.5", "2.5 1.25 1.0", 1), 16,
         "line has 3 values, expected 4 or 7"),
        (POINTS.replace("0.5 1.25", "nan 1.25", 1), 12, "coordinate is not finite ('nan')"),
        (POINTS.replace("2.5 0.25 1.0", "2.5 0.25 inf", 1), 15, "coordinate is not finite"),
        (POINTS.replace("1.5 0.25", "1e999 0.25", 1), 13, "coordinate is not finite ('1e999')"),
        (POINTS.replace("2.5 1.25 1.0 0.5", "2.5 1.25 1.0 -inf", 1), 16,
         "intensity is not finite"),
        (POINTS.replace("1.5 0.25", "1.5 \x00\x01", 1), 13, "binary data (byte 0x00)"),
        (POINTS.replace("1.5 1.25", "1.5 1,25", 1), 14, "'1,25' is not a number"),
        (POINTS.replace("2.5 0.25 1.0 0.5\n", "\n", 1), 15, "line has 0 values"),
    ],
)
def test_read_chunk_errors(tmp_path: Path, points: str, line: int, message: str) -> None:
    for eol in ("\n", "\r\n"):
        text = (HEADER + points).replace("\n", eol)
        err = _read_error(_write(tmp_path, text))
        assert err.line == line
        assert message in err.message


def test_read_chunk_error_in_second_scan(tmp_path: Path) -> None:
    text = GOOD + GOOD.replace("2.5 1.25 1.0 0.5", "2.5 1.25 abc 0.5")
    err = _read_error(_write(tmp_path, text))
    assert err.line == 16 + 16
    assert err.message == "'abc' is not a number"


def test_file_changed_after_indexing(tmp_path: Path) -> None:
    path = _write(tmp_path, GOOD)
    (h,) = index_ptx(path, 2)
    Path(path).write_text(GOOD[: h.chunk_offsets[1] + 5])
    with pytest.raises(PTXFormatError, match="changed since it was indexed") as e:
        read_chunk(h, 1)
    assert e.value.line == 15
    # same length, but chunk 1's bytes now hold four short lines where two were
    a, b = h.chunk_offsets[1], h.chunk_offsets[2]
    assert b - a == 34
    Path(path).write_text(GOOD[:a] + "1 1 1 1\n" * 3 + "1 1 1 1 0\n" + GOOD[b:])
    with pytest.raises(PTXFormatError, match="more text after them: the file changed") as e:
        read_chunk(h, 1)
    assert e.value.line == 17


def test_read_columns_is_any_column_range_of_the_scan(tmp_path: Path) -> None:
    rng = np.random.default_rng(8)
    scans = [random_scan(rng, 9, 5, False), random_scan(rng, 7, 3, True)]
    path = str(tmp_path / "two.ptx")
    write_ptx(path, scans)
    for h in index_ptx(path, 1):
        whole = read_scan(h)
        off = h.chunk_offsets
        for c0, c1 in [(0, h.columns), (0, 1), (2, 5), (h.columns - 1, h.columns)]:
            part = read_columns(h, c0, c1, off[c0], off[c1])
            assert part.columns == (c0, c1)
            np.testing.assert_array_equal(part.xyz, whole.xyz[c0:c1])
            np.testing.assert_array_equal(part.intensity, whole.intensity[c0:c1])
            if whole.rgb is not None:
                np.testing.assert_array_equal(part.rgb, whole.rgb[c0:c1])
        with pytest.raises(ValueError, match="columns"):
            read_columns(h, 3, 3, off[3], off[3])


def test_read_columns_error_names_the_absolute_line(tmp_path: Path) -> None:
    path = _write(tmp_path, GOOD.replace("2.5 1.25 1.0 0.5", "2.5 1.25 abc 0.5"))
    (h,) = index_ptx(path, 1)
    with pytest.raises(PTXFormatError) as e:
        read_columns(h, 1, 3, h.chunk_offsets[1], h.chunk_offsets[3])
    assert e.value.line == 16
    assert e.value.message == "'abc' is not a number"


@pytest.mark.parametrize("piece_bytes", [1, 100, 4 << 20])
def test_read_columns_in_pieces_is_the_same_read(tmp_path: Path, monkeypatch,
                                                 piece_bytes: int) -> None:
    """Columns parsed piece by piece as they are read (``column_offsets``) are the columns
    parsed at once, for pieces of one column, of a few, of all."""
    monkeypatch.setattr(ptx_read, "PARSE_PIECE_BYTES", piece_bytes)
    rng = np.random.default_rng(9)
    path = str(tmp_path / "pieces.ptx")
    write_ptx(path, [random_scan(rng, 40, 13, False), random_scan(rng, 11, 6, True)])
    origin = (637000.0, 849000.0, 430.0)
    for h in index_ptx(path, 1):
        off = h.chunk_offsets
        for c0, c1 in [(0, h.columns), (3, 9), (h.columns - 1, h.columns)]:
            whole = read_columns(h, c0, c1, off[c0], off[c1], origin)
            part = read_columns(h, c0, c1, off[c0], off[c1], origin,
                                column_offsets=off[c0:c1 + 1])
            np.testing.assert_array_equal(part.xyz, whole.xyz)
            np.testing.assert_array_equal(part.offsets, whole.offsets)
            np.testing.assert_array_equal(part.intensity, whole.intensity)
            if whole.rgb is not None:
                np.testing.assert_array_equal(part.rgb, whole.rgb)
        with pytest.raises(ValueError, match="column offsets do not fit"):
            read_columns(h, 0, 3, off[0], off[3], column_offsets=off[0:3])


def test_a_bad_token_in_a_later_piece_names_its_line(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(ptx_read, "PARSE_PIECE_BYTES", 200)
    rng = np.random.default_rng(10)
    path = str(tmp_path / "bad-piece.ptx")
    write_ptx(path, [random_scan(rng, 40, 13, False)])
    (h,) = index_ptx(path, 1)
    lines = Path(path).read_text().split("\n")
    bad = h.data_line + 30 * h.rows + 5  # 1-based: column 30, row 5
    fields = lines[bad - 1].split()
    fields[2] = "1.2.3"
    lines[bad - 1] = " ".join(fields)
    Path(path).write_text("\n".join(lines))
    (h,) = index_ptx(path, 1)
    off = h.chunk_offsets
    with pytest.raises(PTXFormatError) as e:
        read_columns(h, 0, h.columns, off[0], off[-1], column_offsets=off)
    assert e.value.line == bad
    assert e.value.message == "'1.2.3' is not a number"
    # cut short after indexing: the pieces before the end are parsed, then the file ends
    Path(path).write_bytes(Path(path).read_bytes()[: off[35]])
    with pytest.raises(PTXFormatError, match="bytes early: it changed since it was indexed"):
        read_columns(h, 32, h.columns, off[32], off[-1], column_offsets=off[32:])


# --------------------------------------------------------------------------- read on, no index


def _read_on(path: str, per: int, origin=None, hint=None, halo: bool = True):
    """A scan read run after run of ``per`` columns, each from where the one before said the
    next starts (a run reads one column before and two after its own, as ingest tasks do)."""
    probe = probe_ptx(path)
    h = probe.header
    start = probe.data_start
    runs, offsets = [], {0: start}
    for c0 in range(0, h.columns, per):
        c1 = min(c0 + per, h.columns)
        lo, hi = (max(c0 - 1, 0), min(c1 + 2, h.columns)) if halo else (c0, c1)
        nxt = max(c1 - 1, 0) if halo else c1
        size = hint if hint is not None else None
        got, found = read_columns_from(h, lo, hi, start, origin, marks=(lo, c0, c1, nxt),
                                       size_hint=size, to_end=hi == h.columns)
        assert found[lo] == start and set(found) == {lo, c0, c1, nxt, hi}
        offsets.update(found)
        runs.append((lo, hi, got))
        start = found[nxt]
    return probe, runs, offsets


@pytest.mark.parametrize(("rgb", "crlf", "final_lf", "piece_bytes", "hint", "per"), [
    (False, False, True, 4 << 20, None, 3),
    (True, True, True, 4 << 20, None, 7),
    (False, False, False, 100, None, 5),
    (True, False, False, 1, 1, 2),       # every guess short: read on line by line
    (False, True, True, 333, 500, 1),
    (False, False, True, 4 << 20, 10 << 20, 40),  # one run, the guess far past the end
])
def test_read_columns_from_is_the_indexed_read(tmp_path: Path, monkeypatch, rgb: bool,
                                               crlf: bool, final_lf: bool, piece_bytes: int,
                                               hint: int | None, per: int) -> None:
    """Runs read without an index, each starting where the one before said, give the indexed
    read's points bit for bit and the index's column offsets, for any piece size and guess."""
    monkeypatch.setattr(ptx_read, "PARSE_PIECE_BYTES", piece_bytes)
    rng = np.random.default_rng(per * 10 + piece_bytes % 97)
    path = str(tmp_path / "on.ptx")
    write_ptx(path, [random_scan(rng, 40, 13, rgb)], crlf=crlf)
    if not final_lf:
        Path(path).write_bytes(Path(path).read_bytes().rstrip())
    (h,) = index_ptx(path, 1)
    origin = (637000.0, 849000.0, 430.0)
    probe, runs, offsets = _read_on(path, per, origin, hint)
    assert probe.size == os.path.getsize(path)
    assert dataclasses.replace(probe.header, chunk_columns=1,
                               chunk_offsets=h.chunk_offsets) == h
    assert probe.one_scan_likely()
    assert offsets == {c: h.chunk_offsets[c] for c in offsets}
    for lo, hi, got in runs:
        want = read_columns(h, lo, hi, h.chunk_offsets[lo], h.chunk_offsets[hi], origin)
        assert got.columns == (lo, hi)
        np.testing.assert_array_equal(got.xyz, want.xyz)
        np.testing.assert_array_equal(got.offsets, want.offsets)
        np.testing.assert_array_equal(got.intensity, want.intensity)
        if rgb:
            np.testing.assert_array_equal(got.rgb, want.rgb)


def test_probe_measures_the_lines_and_guesses_several_scans(tmp_path: Path) -> None:
    rng = np.random.default_rng(11)
    scan = random_scan(rng, 300, 50, False)
    one, two = str(tmp_path / "one.ptx"), str(tmp_path / "two.ptx")
    write_ptx(one, [scan])
    write_ptx(two, [scan, scan])
    (h,) = index_ptx(one, 1)
    p = probe_ptx(one)
    actual = (h.chunk_offsets[-1] - h.chunk_offsets[0]) / h.n_points
    assert abs(p.line_bytes - actual) < 0.05 * actual
    assert p.one_scan_likely()
    assert not probe_ptx(two).one_scan_likely(factor=1.5)
    for text, message in [(b"", "file is empty"), (b" \n\t", "only whitespace"),
                          (HEADER.encode() + b"1 2 3\n", "line has 3 values")]:
        with pytest.raises(PTXFormatError, match=message):
            probe_ptx(_write(tmp_path, text))


@pytest.mark.parametrize("tail", ["", "\n", "  \n\n\t\r\n  ", "\n" * 70_000])
def test_the_last_run_accepts_trailing_whitespace(tmp_path: Path, tail: str) -> None:
    path = _write(tmp_path, GOOD + tail)
    _, runs, offsets = _read_on(path, 2, hint=64)
    assert offsets[3] == len(GOOD)


@pytest.mark.parametrize("after", [HEADER + POINTS, "garbage\n", "\n\n   x"])
def test_the_last_run_finds_text_after_the_scan(tmp_path: Path, after: str) -> None:
    path = _write(tmp_path, GOOD + after)
    with pytest.raises(TextAfterScan) as e:
        _read_on(path, 2, hint=64)
    assert e.value.path == path
    assert len(GOOD) <= e.value.offset < len(GOOD) + len(after)
    data = Path(path).read_bytes()
    assert data[e.value.offset:e.value.offset + 1] == after.lstrip()[:1].encode()
    assert data[len(GOOD):e.value.offset].strip() == b""


@pytest.mark.parametrize(("keep", "tail"), [
    (len(HEADER) + 17 * k - cut, tail) for k, cut, tail in [
        (5, 0, ""), (5, 3, ""), (3, 1, ""), (1, 0, ""), (0, 0, ""),
        (5, 10, ""),      # cut inside a value: the last line has 2 values
        (5, 10, "\n"),    # ... and ends with an LF
        (3, 0, "   "),    # blanks after the last whole line, no LF
        (2, 0, "\n\n"),   # blank lines after the last whole line
    ]])
def test_a_truncated_scan_is_reported_as_the_index_does(tmp_path: Path, keep: int,
                                                        tail: str) -> None:
    """However the file was cut (an interrupted copy), the read without an index says what the
    index says: the scan is truncated, after the lines the index counts."""
    path = _write(tmp_path, GOOD[:keep] + tail)
    want = _index_error(path)
    for per, hint in [(1, 8), (3, None), (2, 1)]:
        with pytest.raises(PTXFormatError) as e:
            _read_on(path, per, hint=hint, halo=False)
        assert (e.value.line, e.value.message) == (want.line, want.message)


def test_read_columns_from_names_the_line_of_a_bad_token(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(ptx_read, "PARSE_PIECE_BYTES", 200)
    rng = np.random.default_rng(12)
    path = str(tmp_path / "bad-on.ptx")
    write_ptx(path, [random_scan(rng, 40, 13, False)])
    lines = Path(path).read_text().split("\n")
    bad = 11 + 30 * 13 + 5  # 1-based: column 30, row 5
    fields = lines[bad - 1].split()
    fields[1] = "4,5"
    lines[bad - 1] = " ".join(fields)
    Path(path).write_text("\n".join(lines))
    with pytest.raises(PTXFormatError) as e:
        _read_on(path, 8, hint=300)
    assert e.value.line == bad
    assert e.value.message == "'4,5' is not a number"


def test_offsets_alone_are_the_offsets_of_a_world_read(tmp_path: Path) -> None:
    """``world=False`` parses the same offsets, intensities and colours, without xyz."""
    rng = np.random.default_rng(13)
    path = str(tmp_path / "alone.ptx")
    write_ptx(path, [random_scan(rng, 30, 11, True)])
    (h,) = index_ptx(path, 1)
    origin = (637000.0, 849000.0, 430.0)
    off = h.chunk_offsets
    both = read_columns(h, 2, 20, off[2], off[20], origin, column_offsets=off[2:21])
    alone = read_columns(h, 2, 20, off[2], off[20], origin, column_offsets=off[2:21],
                         world=False)
    on, _ = read_columns_from(h, 2, 20, off[2], origin, world=False)
    assert both.xyz is not None and alone.xyz is None and on.xyz is None
    for got in (alone, on):
        np.testing.assert_array_equal(got.offsets, both.offsets)
        np.testing.assert_array_equal(got.intensity, both.intensity)
        np.testing.assert_array_equal(got.rgb, both.rgb)
    np.testing.assert_array_equal(np.array(origin) + both.offsets.astype(np.float64), both.xyz)
    with pytest.raises(ValueError, match="need offsets"):
        read_columns(h, 2, 20, off[2], off[20], world=False)


def test_a_long_point_line_is_read_as_the_index_reads_it(tmp_path: Path) -> None:
    """A point line far longer than a header line (here padded with 70 000 blanks) is read
    without an index as with one, in buffers that grow past it."""
    rng = np.random.default_rng(14)
    path = str(tmp_path / "long.ptx")
    write_ptx(path, [random_scan(rng, 12, 5, False)])
    lines = Path(path).read_text().split("\n")
    lines[11 + 23] = lines[11 + 23] + " " * 70_000
    Path(path).write_text("\n".join(lines))
    (h,) = index_ptx(path, 1)
    want = read_scan(h)
    for hint in (None, 1000):
        got, _ = read_columns_from(probe_ptx(path).header, 0, 12, h.chunk_offsets[0],
                                   size_hint=hint, to_end=True)
        np.testing.assert_array_equal(got.xyz, want.xyz)
        np.testing.assert_array_equal(got.intensity, want.intensity)
