"""Tests of the PTX text kernels against plain Python: float(), str.split, f-strings."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from furnace_wall.tasks.textparse import (
    TextParseError,
    find_byte,
    format_line_bytes,
    format_point_lines,
    parse_floats,
    parse_point_lines,
    record_line_starts,
    skip_whitespace,
)

SETTINGS = settings(max_examples=150, deadline=None, database=None,
                    suppress_health_check=[HealthCheck.too_slow])


def _buf(text: str | bytes) -> np.ndarray:
    if isinstance(text, str):
        text = text.encode()
    return np.frombuffer(text, dtype=np.uint8).copy()


def _parse1(token: str) -> float:
    out = parse_floats(token.encode())
    assert out.size == 1
    return float(out[0])


def _ulps(a: float, b: float) -> int:
    ia = struct.unpack("<q", struct.pack("<d", a))[0]
    ib = struct.unpack("<q", struct.pack("<d", b))[0]
    return abs(ia - ib)


# --------------------------------------------------------------------------- numbers


@SETTINGS
@given(st.floats(allow_nan=False, allow_infinity=False, min_value=-1e300, max_value=1e300))
def test_floats_written_by_python_parse_exactly(x: float) -> None:
    for token in (repr(x), f"{x:.6f}", f"{x:.17e}", f"{x:.3g}", f"{x:.15g}", f"{x:.12E}"):
        expected = float(token)
        got = _parse1(token)
        if abs(expected) >= 2.2250738585072014e-308 or expected == 0.0:
            assert got == expected, token
        else:  # subnormal results: documented to be within one unit in the last place
            assert _ulps(got, expected) <= 1, token


@st.composite
def decimal_tokens(draw: st.DrawFn, max_digits: int = 18) -> str:
    """[sign] int-digits [. frac-digits] [e exp] with at most ``max_digits`` digits in all."""
    n_int = draw(st.integers(0, max_digits))
    n_frac = draw(st.integers(0 if n_int else 1, max_digits - n_int))
    digits = draw(st.text("0123456789", min_size=n_int + n_frac, max_size=n_int + n_frac))
    sign = draw(st.sampled_from(["", "-", "+"]))
    token = sign + digits[:n_int]
    if n_frac or draw(st.booleans()):
        token += "." + digits[n_int:]
    if draw(st.booleans()):
        token += draw(st.sampled_from("eE")) + draw(st.sampled_from(["", "+", "-"])) + str(
            draw(st.integers(0, 40)))
    return token


@SETTINGS
@given(decimal_tokens())
def test_decimal_tokens_parse_to_the_nearest_double(token: str) -> None:
    assert _parse1(token) == float(token), token


@SETTINGS
@given(decimal_tokens(max_digits=40))
def test_long_tokens_parse_within_one_ulp(token: str) -> None:
    got, expected = _parse1(token), float(token)
    assert got == expected or _ulps(got, expected) <= 1, token


@pytest.mark.parametrize(
    ("token", "expected"),
    [("637012.240000", 637012.24), ("849028.310000", 849028.31), ("-0.005630", -0.00563),
     ("0", 0.0), ("-0", 0.0), ("007.50", 7.5), (".5", 0.5), ("5.", 5.0), ("+3", 3.0),
     ("1e3", 1000.0), ("1E-3", 0.001), ("0.000000000000000000000000123", 1.23e-25),
     ("9007199254740993", 9007199254740992.0),
     ("123456789012345678901234567890", 1.2345678901234568e29),
     ("1e-400", 0.0), ("2.5e-320", 2.5e-320)],
)
def test_known_tokens(token: str, expected: float) -> None:
    got = _parse1(token)
    assert got == expected
    assert got == float(token)


@pytest.mark.parametrize("token", ["nan", "NaN", "-nan", "inf", "-Inf", "+infinity", "1e999",
                                   "-1e400"])
def test_non_finite_tokens_parse_as_non_finite(token: str) -> None:
    got = _parse1(token)
    assert not math.isfinite(got)
    assert math.isnan(got) == math.isnan(float(token))


@pytest.mark.parametrize("token", ["1.2.3", "abc", "-", ".", "+", "1e", "1e+", "--1", "1-2",
                                   "0x10", "1,5", "e5", "1.5f", "infx", "na", "١"])
def test_bad_tokens_are_not_numbers(token: str) -> None:
    with pytest.raises(TextParseError, match="is not a number") as e:
        parse_floats(f"1 {token} 2".encode())
    assert token.encode().decode("latin-1") in e.value.message or token in e.value.message


def test_control_bytes_are_binary() -> None:
    with pytest.raises(TextParseError, match=r"binary data \(byte 0x00\)"):
        parse_floats(b"1 \x00\x01 2")
    with pytest.raises(TextParseError, match=r"binary data \(byte 0x07\)"):
        parse_floats(b"1.5\x07")


def test_parse_floats_separators_and_count() -> None:
    np.testing.assert_array_equal(parse_floats(b" 1\t2  3\r\n"), [1.0, 2.0, 3.0])
    assert parse_floats(b"   ").size == 0
    with pytest.raises(TextParseError, match="more than 3 numbers"):
        parse_floats(b"1 2 3 4", max_count=3)


# --------------------------------------------------------------------------- line scanning


def _naive_line_starts(data: bytes, done: int, step: int, total: int) -> list[int]:
    """Offsets just past each LF at which the count of complete lines is a multiple of step
    or equals total (counting starts with ``done`` complete lines), up to ``total``."""
    out = []
    count = done
    for i, c in enumerate(data):
        if count >= total:
            break
        if c == 10:
            count += 1
            if count % step == 0 or count == total:
                out.append(i + 1)
    return out


@SETTINGS
@given(st.binary(max_size=400).map(lambda b: b.replace(b"\x00", b"\n")),
       st.integers(1, 7), st.integers(0, 80), st.integers(0, 5), st.integers(1, 97))
def test_record_line_starts_matches_a_naive_counter(data: bytes, step: int, total: int,
                                                    done: int, block: int) -> None:
    done = min(done, total)
    buf = _buf(data)
    expected = _naive_line_starts(data, done, step, total)
    out = np.zeros(total // step + 2, dtype=np.int64)
    n_out = 0
    pos = 0
    d = done
    # walk in blocks of ``block`` bytes, as the index does with its reused buffer
    while pos < buf.size and d < total:
        blk = buf[pos:pos + block].copy()
        p, d, n_out = record_line_starts(blk, 0, blk.size, d, step, total, pos, out, n_out)
        pos += p
    assert out[:n_out].tolist() == expected
    assert d == min(total, done + data.count(b"\n"))


def test_record_line_starts_with_many_lines_per_sub_block() -> None:
    lines = b"".join(b"%d 1 2 3\n" % k for k in range(20000))
    buf = _buf(lines)
    for step in (1, 3, 64, 65, 999, 20000):
        expected = _naive_line_starts(lines, 0, step, 20000)
        out = np.zeros(len(expected), dtype=np.int64)
        pos, done, n = record_line_starts(buf, 0, buf.size, 0, step, 20000, 0, out, 0)
        assert (pos, done, n) == (buf.size, 20000, len(expected))
        assert out.tolist() == expected


def test_record_line_starts_refuses_a_small_out() -> None:
    with pytest.raises(ValueError, match="room"):
        record_line_starts(_buf(b"a\nb\nc\n"), 0, 6, 0, 1, 3, 0, np.zeros(2, np.int64), 0)


def test_skip_whitespace_and_find_byte() -> None:
    buf = _buf(b" \t\r\n\n  x\n")
    assert skip_whitespace(buf, 0, buf.size) == (7, 2)
    assert skip_whitespace(buf, 0, 4) == (4, 1)
    assert find_byte(buf, 0, buf.size, 10) == 3
    assert find_byte(buf, 5, buf.size, 10) == 8
    assert find_byte(buf, 5, 8, 10) == -1
    with pytest.raises(ValueError, match="outside"):
        find_byte(buf, 0, 100, 10)


# --------------------------------------------------------------------------- point lines


def _naive_points(text: str, n_values: int, m: np.ndarray):
    xyz, inten, rgb = [], [], []
    for line in text.splitlines():
        if not line.strip():
            continue
        v = [float(t) for t in line.split()]
        assert len(v) == n_values
        if v[0] == v[1] == v[2] == 0.0:
            xyz.append([math.nan] * 3)
            inten.append(math.nan)
            rgb.append([0, 0, 0])
        else:
            xyz.append([v[0] * m[0][j] + v[1] * m[1][j] + v[2] * m[2][j] + m[3][j]
                        for j in range(3)])
            inten.append(v[3])
            rgb.append([round(c) for c in v[4:7]] if n_values == 7 else [0, 0, 0])
    return np.array(xyz), np.array(inten, dtype=np.float32), np.array(rgb, dtype=np.uint8)


@st.composite
def point_texts(draw: st.DrawFn):
    n_values = draw(st.sampled_from([4, 7]))
    n = draw(st.integers(1, 12))
    eol = draw(st.sampled_from(["\n", "\r\n"]))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    seps = [" ", "  ", "\t", " \t "]
    lines = []
    for _ in range(n):
        if rng.random() < 0.2:
            vals = ["0", "0", "0", "0.500000"]
        else:
            x = rng.uniform(-1e6, 1e6, 4) * 10.0 ** rng.integers(-6, 1, 4)
            fmt = ["{:.6f}", "{!r}", "{:.3e}"]
            vals = [fmt[rng.integers(3)].format(float(v)) for v in x]
        if n_values == 7:
            vals += [str(int(c)) for c in rng.integers(0, 256, 3)]
        line = seps[rng.integers(4)] if rng.random() < 0.3 else ""
        line += vals[0] + "".join(seps[rng.integers(4)] + t for t in vals[1:])
        lines.append(line + (" \t" if rng.random() < 0.3 else ""))
    text = eol.join(lines) + draw(st.sampled_from(["", eol, eol + "  \n\n"]))
    return text, n, n_values


@SETTINGS
@given(point_texts(), st.integers(0, 3))
def test_point_lines_match_a_naive_parser(case, seed: int) -> None:
    text, n, n_values = case
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    m = np.eye(4)
    m[:3, :3] = q
    m[3, :3] = rng.uniform(-1e6, 1e6, 3)
    got = parse_point_lines(_buf(text), n, n_values, m)
    xyz, inten, rgb = _naive_points(text, n_values, m)
    np.testing.assert_allclose(got.xyz, xyz, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(np.isnan(got.xyz), np.isnan(xyz))
    np.testing.assert_array_equal(got.intensity, inten)
    if n_values == 7:
        assert got.rgb is not None
        np.testing.assert_array_equal(got.rgb, rgb)
    else:
        assert got.rgb is None
    assert got.offsets is None
    # the store's form, in the same pass: float32 offsets from an origin near the points, and
    # the world points those offsets make again
    origin = m[3, :3] + rng.uniform(-50, 50, 3)
    off = parse_point_lines(_buf(text), n, n_values, m, origin)
    assert off.offsets is not None and off.offsets.dtype == np.float32
    np.testing.assert_array_equal(off.offsets, (got.xyz - origin).astype(np.float32))
    np.testing.assert_array_equal(off.xyz, off.offsets.astype(np.float64) + origin)
    np.testing.assert_array_equal(off.intensity, got.intensity)


def test_world_transform_in_float64() -> None:
    m = np.eye(4)
    m[2, 2] = 2.0
    m[3, :3] = [600000.0, 800000.0, 400.0]
    got = parse_point_lines(_buf(b"37012.240000 49028.310000 15.830000 0.034912\n"), 1, 4, m)
    assert got.xyz.dtype == np.float64
    assert got.xyz[0].tolist() == [637012.24, 849028.31, 431.66]
    assert got.intensity.dtype == np.float32
    assert got.intensity[0] == np.float32(0.034912)


M4 = np.eye(4)


@pytest.mark.parametrize(
    ("text", "n_lines", "n_values", "line", "message"),
    [
        (b"1 2 3 4\n1 2 1.2.3 4\n", 2, 4, 1, "'1.2.3' is not a number"),
        (b"1 2 3 4\n1 2 3 4 5\n", 2, 4, 1, "line has 5 values, expected 4 or 7"),
        (b"1 2 3 4\n1 2 3\n", 2, 4, 1, "line has 3 values, expected 4 or 7"),
        (b"1 2 3 4\n\n1 2 3 4\n", 3, 4, 1, "line has 0 values, expected 4 or 7"),
        (b"1 2 3 4\n1 2 3 4 5 6 7\n", 2, 4, 1,
         "line has 7 values, expected 4 as on the scan's first point line"),
        (b"1 2 3 4 5 6 7\n1 2 3 4\n", 2, 7, 1,
         "line has 4 values, expected 7 as on the scan's first point line"),
        (b"1 2 3 4 5 6 7 8 9\n", 1, 7, 0, "line has 9 values, expected 4 or 7"),
        (b"1 2 3 4\n1 nan 3 4\n", 2, 4, 1, "coordinate is not finite ('nan')"),
        (b"1 2 inf 4\n", 1, 4, 0, "coordinate is not finite ('inf')"),
        (b"1 2 3 4\n1 2 3 4\n1e999 2 3 4\n", 3, 4, 2, "coordinate is not finite ('1e999')"),
        (b"1 2 3 nan\n", 1, 4, 0, "intensity is not finite"),
        (b"1 2 3 4 255 256 0\n", 1, 7, 0, "colour value '256' is outside 0..255"),
        (b"1 2 3 4 -1 0 0\n", 1, 7, 0, "colour value '-1' is outside 0..255"),
        (b"1 2 3 4\n1 2\x00 3 4\n", 2, 4, 1, "binary data (byte 0x00)"),
        (b"1 2 3 4\r\n1 2 3 4\r\n", 3, 4, 2, "expected 3 point lines here, found 2"),
        (b"1 2 3 4\n1 2 3 4\n", 1, 4, 1, "found more text after them"),
    ],
)
def test_point_line_errors(text: bytes, n_lines: int, n_values: int, line: int,
                           message: str) -> None:
    with pytest.raises(TextParseError) as e:
        parse_point_lines(_buf(text), n_lines, n_values, M4)
    assert e.value.line_index == line
    assert message in e.value.message


def test_point_lines_without_final_newline_and_with_crlf() -> None:
    got = parse_point_lines(_buf(b"1 2 3 0.5\r\n0 0 0 0.5\r\n-4 5 6 0.25"), 3, 4, M4)
    assert got.xyz[0].tolist() == [1.0, 2.0, 3.0]
    assert np.isnan(got.xyz[1]).all()
    assert np.isnan(got.intensity[1])
    assert got.xyz[2].tolist() == [-4.0, 5.0, 6.0]
    assert got.intensity[2] == 0.25


@pytest.mark.parametrize("end", [b"", b"\n", b"\r\n", b" \t", b"\n \n"])
def test_point_lines_with_long_digit_runs_at_any_end(end: bytes) -> None:
    # runs of 18, 19, 21 and 22 digits: past 18 the fast path's integer would wrap round, so
    # those tokens go to the slow path; last on a text that ends with or without a newline
    toks = [b"123456789012345678", b"-1234567890123456789", b"0.00000000000000000012345",
            b"98765432109876543210.5"]
    buf = _buf(b" ".join(toks) + end)
    before = buf.copy()
    got = parse_point_lines(buf, 1, 4, M4)
    assert got.xyz[0].tolist() == [float(t) for t in toks[:3]]
    assert got.intensity[0] == np.float32(float(toks[3]))
    np.testing.assert_array_equal(buf, before)  # the caller's bytes, as they were


def test_point_lines_end_where_the_buffer_ends() -> None:
    # a piece of a larger buffer (as the ingest parses a chunk): the digits after the piece's
    # last token are not its
    whole = _buf(b"1 2 3 0.5\n-4 5 6 0.25" + b"987654321\n")
    got = parse_point_lines(whole[:21], 2, 4, M4)
    assert got.xyz[1].tolist() == [-4.0, 5.0, 6.0]
    assert got.intensity[1] == 0.25


def test_point_lines_with_exponents_and_signs() -> None:
    got = parse_point_lines(_buf(b"+1e2 -2.5E-1 .5 1e0\n"), 1, 4, M4)
    assert got.xyz[0].tolist() == [100.0, -0.25, 0.5]


# --------------------------------------------------------------------------- formatting


def _format_all(xyz, inten, rgb, decimals=6, crlf=False, out_bytes=1 << 16) -> bytes:
    xyz = np.ascontiguousarray(xyz, dtype=np.float64)
    out = np.empty(out_bytes, dtype=np.uint8)
    parts = []
    p = 0
    while p < xyz.shape[0]:
        p, nb = format_point_lines(xyz, inten, rgb, p, decimals, crlf, out)
        parts.append(bytes(out[:nb]))
    return b"".join(parts)


def _naive_fixed(v: float, d: int) -> str:
    """Round half away from zero on the float64 product, no sign on zero (the writer's rule)."""
    q = int(math.floor(abs(v) * 10.0**d + 0.5))
    s = f"{q // 10**d}.{q % 10**d:0{d}d}"
    return "-" + s if v < 0 and q else s


@SETTINGS
@given(st.lists(st.tuples(st.floats(-1e6, 1e6), st.floats(-1e6, 1e6), st.floats(-1e6, 1e6),
                          st.floats(0, 1)), min_size=1, max_size=40),
       st.integers(1, 9), st.booleans(), st.booleans())
def test_format_matches_python_formatting(rows, decimals: int, crlf: bool, with_rgb: bool):
    arr = np.array(rows, dtype=np.float64)
    xyz = arr[:, :3].copy()
    ok = (np.abs(xyz) * 10.0**decimals + 0.5 >= 1).any(axis=1)
    xyz = xyz[ok]
    inten = arr[ok, 3].copy()
    if xyz.shape[0] == 0:
        return
    xyz[::3] = np.nan  # some missing returns
    rgb = (np.arange(xyz.shape[0] * 3, dtype=np.int64).reshape(-1, 3) * 37 % 256).astype(
        np.uint8) if with_rgb else None
    eol = "\r\n" if crlf else "\n"
    expected = []
    for k in range(xyz.shape[0]):
        if np.isnan(xyz[k]).any():
            vals = ["0", "0", "0", _naive_fixed(0.5, decimals)] + (["0"] * 3 if with_rgb else [])
        else:
            vals = [_naive_fixed(float(v), decimals) for v in (*xyz[k], inten[k])]
            if with_rgb:
                vals += [str(int(c)) for c in rgb[k]]
        expected.append(" ".join(vals) + eol)
    # a small buffer forces many calls: the concatenation must not depend on it
    small = _format_all(xyz, inten, rgb, decimals, crlf, format_line_bytes(decimals))
    assert small.decode() == "".join(expected)
    assert _format_all(xyz, inten, rgb, decimals, crlf) == small


@SETTINGS
@given(st.floats(-1e6, 1e6), st.integers(1, 9))
def test_fixed_point_agrees_with_python_away_from_ties(v: float, d: int) -> None:
    scaled = abs(v) * 10.0**d
    frac = scaled - math.floor(scaled)
    if abs(frac - 0.5) < 1e-3 or round(v, d) == 0:
        return  # near a tie the writer rounds the float64 product half away from zero
    xyz = np.array([[v, 1.0, 1.0]])
    text = _format_all(xyz, np.array([0.5]), None, d).decode()
    assert text.split()[0] == f"{v:.{d}f}"


def test_format_refuses_points_that_read_back_as_missing() -> None:
    out = np.empty(4096, dtype=np.uint8)
    with pytest.raises(ValueError, match="point 1 .* rounds to 0 0 0"):
        format_point_lines(np.array([[1.0, 0, 0], [1e-7, -1e-7, 0]]), np.zeros(2), None, 0, 6,
                           False, out)
    with pytest.raises(ValueError, match="not finite or too large"):
        format_point_lines(np.array([[np.inf, 0, 0]]), np.zeros(1), None, 0, 6, False, out)
    with pytest.raises(ValueError, match="not finite or too large"):
        format_point_lines(np.array([[1.0, 0, 0]]), np.array([np.nan]), None, 0, 6, False, out)


def test_format_round_trips_through_the_parser() -> None:
    rng = np.random.default_rng(5)
    xyz = rng.uniform(-700000, 700000, (500, 3))
    xyz[rng.random(500) < 0.2] = np.nan
    inten = rng.uniform(0, 1, 500)
    rgb = rng.integers(0, 256, (500, 3), dtype=np.uint8)
    text = _format_all(xyz, inten, rgb, 6, True)
    got = parse_point_lines(_buf(text), 500, 7, M4)
    np.testing.assert_allclose(got.xyz, xyz, atol=5.0001e-7, rtol=0)
    np.testing.assert_array_equal(np.isnan(got.xyz), np.isnan(xyz))
    valid = ~np.isnan(xyz[:, 0])
    np.testing.assert_allclose(got.intensity[valid], inten[valid], atol=1e-6)
    np.testing.assert_array_equal(got.rgb[valid], rgb[valid])
    assert (got.rgb[~valid] == 0).all()
