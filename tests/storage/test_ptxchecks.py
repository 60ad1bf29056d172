"""The index pass's checks of PTX structure: header counts past the limits, refused at their
line before anything is sized by them, and a blank line among the points reported at that line
with the point parser's words, wherever it is and however the file is read in blocks."""

from __future__ import annotations

from pathlib import Path

import pytest

from furnace_wall.storage import ptxchecks
from furnace_wall.storage.errors import PTXFormatError
from furnace_wall.storage.ptx import index_ptx
from furnace_wall.storage.ptxchecks import (
    EMPTY_LINE,
    MAX_GRID_COUNT,
    MAX_SCAN_POINTS,
    check_count,
    check_points,
)

REST = "0 0 0\n1 0 0\n0 1 0\n0 0 1\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n"  # header lines 3-10
HEADER = "3\n2\n" + REST
PL = [f"{c}.5 {r}.25 1.0 0.5\n" for c in range(3) for r in range(2)]  # 6 point lines
GOOD = HEADER + "".join(PL)  # 16 lines


def index_error(tmp_path: Path, text: str) -> PTXFormatError:
    path = tmp_path / "s.ptx"
    path.write_text(text)
    with pytest.raises(PTXFormatError) as info:
        index_ptx(str(path), 2, block_bytes=64)
    assert info.value.path == str(path)
    return info.value


# ------------------------------------------------------------------ header counts


def test_the_limits_are_what_scanners_could_make():
    assert MAX_GRID_COUNT == 4194304 and MAX_SCAN_POINTS == 17179869184


@pytest.mark.parametrize(("text", "line", "message"), [
    (f"{MAX_GRID_COUNT + 1}\n2\n" + REST, 1,
     "4194305 columns for scan 1: more than the 4194304 a scan can have (not a PTX header?)"),
    (f"3\n{MAX_GRID_COUNT + 1}\n" + REST, 2,
     "4194305 rows for scan 1: more than the 4194304 a scan can have (not a PTX header?)"),
    (GOOD + f"{MAX_GRID_COUNT + 1}\n2\n" + REST, 17,
     "4194305 columns for scan 2: more than the 4194304 a scan can have (not a PTX header?)"),
    (f"{1 << 17}\n{(1 << 17) + 1}\n" + REST, 2,
     "131072 x 131073 points for scan 1: more than the 17179869184 a scan can have"),
    (GOOD + f"{(1 << 17) + 1}\n{1 << 17}\n" + REST, 18,
     "131073 x 131072 points for scan 2: more than the 17179869184 a scan can have"),
])
def test_a_count_past_the_limits_is_refused_at_its_line(tmp_path, text, line, message):
    err = index_error(tmp_path, text)
    assert (err.line, err.message) == (line, message)


@pytest.mark.parametrize("text", [f"{MAX_GRID_COUNT}\n2\n" + REST, f"3\n{MAX_GRID_COUNT}\n" + REST,
                                  f"{1 << 17}\n{1 << 17}\n" + REST])
def test_counts_at_the_limits_are_accepted(tmp_path, text):
    """At the limit the header is good: the file is refused only for holding no points."""
    err = index_error(tmp_path, text)
    assert err.line == 10 and "scan 1 is truncated" in err.message


def test_the_checks_themselves():
    check_count("p", 3, "rows", 0, MAX_GRID_COUNT)
    check_points("p", 3, 0, MAX_GRID_COUNT, MAX_SCAN_POINTS // MAX_GRID_COUNT)
    with pytest.raises(PTXFormatError) as info:
        check_count("p", 3, "rows", 4, MAX_GRID_COUNT + 1)
    assert str(info.value) == ("p:3: 4194305 rows for scan 5: more than the 4194304 a scan can "
                               "have (not a PTX header?)")
    with pytest.raises(PTXFormatError) as info:
        check_points("p", 7, 1, 2, MAX_SCAN_POINTS // 2 + 1)
    assert str(info.value) == ("p:7: 2 x 8589934593 points for scan 2: more than the "
                               "17179869184 a scan can have")


# ------------------------------------------------------------------ a blank line among the points


def points_with_blank(at: int, blank: str = "\n") -> str:
    """The 6 point lines with a blank line put before point ``at`` (0-based)."""
    return "".join(PL[:at]) + blank + "".join(PL[at:])


CASES = {
    # where the blank is: (file, its line)
    "middle": (HEADER + points_with_blank(3), 14),
    "before-last": (HEADER + points_with_blank(5), 16),
    "second-point": (HEADER + points_with_blank(1), 12),
    "spaces-and-cr": (HEADER + points_with_blank(3, " \t\r\n"), 14),
    "second-scan": (GOOD + HEADER + points_with_blank(3), 30),
    "first-of-two": (HEADER + points_with_blank(3) + GOOD, 14),
    "truncated": (HEADER + "".join(PL[:3]) + "\n" + PL[3], 14),
    "truncated-second": (GOOD + HEADER + "".join(PL[:2]) + "\n" + PL[3], 29),
    "two-blanks": (HEADER + "".join(PL[:2]) + "\n" + PL[2] + "\n" + "".join(PL[3:]), 13),
}


@pytest.mark.parametrize("block", [3, 17, 40, 1 << 20, None])
@pytest.mark.parametrize("case", CASES)
def test_a_blank_line_among_the_points_is_reported_where_it_is(tmp_path, monkeypatch, case,
                                                               block):
    """In blocks of a few bytes (lines cut across blocks) as in one block (and in the module's
    own blocks: None), the first blank line is named, not the damage it makes further on."""
    if block is not None:
        monkeypatch.setattr(ptxchecks, "_BLOCK", block)
    text, line = CASES[case]
    assert text.splitlines()[line - 1].strip() == ""
    err = index_error(tmp_path, text)
    assert (err.line, err.message) == (line, EMPTY_LINE)


@pytest.mark.parametrize("block", [3, 1 << 20])
def test_a_blank_line_outside_the_points_is_not_blamed(tmp_path, monkeypatch, block):
    """Blank lines between scans are allowed: a bad header after them is reported as itself."""
    monkeypatch.setattr(ptxchecks, "_BLOCK", block)
    err = index_error(tmp_path, GOOD + "\n\n" + "x\n" + HEADER[2:] + "".join(PL))
    assert err.line == 19 and "found 'x'" in err.message
    path = tmp_path / "two.ptx"
    path.write_text(GOOD + "\n \n" + GOOD + "\n")
    assert len(index_ptx(str(path), 2)) == 2


@pytest.mark.parametrize("block", [3, 1 << 20])
def test_a_truncated_scan_ending_in_blank_lines_stays_truncated(tmp_path, monkeypatch, block):
    """Whitespace at the end of the file, after a scan cut short, is not a blank line among its
    points: no point follows it."""
    monkeypatch.setattr(ptxchecks, "_BLOCK", block)
    err = index_error(tmp_path, HEADER + "".join(PL[:4]) + "\n")
    assert (err.line, err.message) == (
        15, "scan 1 is truncated: expected 6 point lines, file ends after 5")
    err = index_error(tmp_path, GOOD + HEADER + "".join(PL[:2]))
    assert (err.line, err.message) == (
        28, "scan 2 is truncated: expected 6 point lines, file ends after 2")


def test_first_blank_reads_only_its_range(tmp_path, monkeypatch):
    """The byte range and the first line number are the caller's; text_after wants text after
    the blank line."""
    monkeypatch.setattr(ptxchecks, "_BLOCK", 4)
    data = b"a\nb\n\nc\n\n  \n"
    path = tmp_path / "f.txt"
    path.write_bytes(data)
    p = str(path)
    assert ptxchecks._first_blank(p, 0, None, 1, False) == 3
    assert ptxchecks._first_blank(p, 0, None, 10, False) == 12
    assert ptxchecks._first_blank(p, 0, 4, 1, False) is None      # "a\nb\n" only
    assert ptxchecks._first_blank(p, 4, None, 3, False) == 3      # from the blank line itself
    assert ptxchecks._first_blank(p, 5, None, 4, False) == 5      # after it: the next
    assert ptxchecks._first_blank(p, 0, None, 1, True) == 3       # "c" follows it
    assert ptxchecks._first_blank(p, 5, None, 4, True) is None    # nothing but blanks follows
    assert ptxchecks._first_blank(p, 0, 2, 1, False) is None


def test_first_blank_stops_reading_at_the_blank_line(tmp_path, monkeypatch):
    """The search reads blocks of whole lines and stops at the first blank one: a blank line
    near the start of a large range is found after a few blocks, not after reading it all."""
    import fsspec

    monkeypatch.setattr(ptxchecks, "_BLOCK", 8)
    path = tmp_path / "f.txt"
    path.write_bytes(b"1 2\n\n" + b"3 4 5 6\n" * 10000)
    fs = fsspec.filesystem("file")
    got = []
    real_open = type(fs).open

    def counting_open(self, p, mode="rb", **kw):
        f = real_open(self, p, mode, **kw)
        read = f.read

        def counted(n=-1):
            b = read(n)
            got.append(len(b))
            return b

        f.read = counted
        return f

    monkeypatch.setattr(type(fs), "open", counting_open)
    assert ptxchecks._first_blank(str(path), 0, None, 1, False) == 2
    assert sum(got) <= 3 * 8
    got.clear()
    assert ptxchecks._first_blank(str(path), 0, None, 1, True) == 2  # text follows at once
    assert sum(got) <= 3 * 8
