"""The CSR layout of the sections shuffle: plane-major, then tile order, split at chunk borders."""

from __future__ import annotations

import pickle

import numpy as np

from furnace_wall.pipeline.stages.sections import layout, split_pieces
from furnace_wall.pipeline.stages.staging import Piece, Pieces, TileJob, TileResult


def naive_layout(results, jobs):
    """Every point as (plane k, tile order, local row) sorted: the output order by definition."""
    rows = []
    for t, (r, j) in enumerate(zip(results, jobs, strict=True)):
        local = 0
        for i, c in enumerate(r.counts):
            for _ in range(int(c)):
                rows.append((r.k_min + i, t, local, r.key, j.k))
                local += 1
    rows.sort(key=lambda x: (x[0], x[1]))
    return rows


def test_layout_matches_the_naive_order():
    rng = np.random.default_rng(3)
    jobs, results = [], []
    for t in range(7):
        k_min = int(rng.integers(-3, 4))
        counts = rng.integers(0, 5, size=int(rng.integers(1, 9)))
        jobs.append(TileJob(k=t // 3, tile=t % 3, c0=0, c1=1, columns=1))
        results.append(TileResult(f"s{t}", k_min, counts.astype(np.int64), 10))
    results.append(TileResult("empty", 0, np.zeros(3, np.int64), 10))
    jobs.append(TileJob(k=9, tile=0, c0=0, c1=1, columns=1))
    k0, offsets, pieces = layout(results, jobs)
    expect = naive_layout(results, jobs)
    assert offsets[-1] == len(expect)
    assert k0 == min(r.k_min for r in results if r.counts.sum())
    got = []
    for p in pieces:
        for i in range(p.n):
            got.append((p.plane + k0, p.key, p.src + i, p.scan, p.dst + i))
    assert [g[4] for g in got] == list(range(len(expect)))
    assert [(g[0], g[1], g[2], g[3]) for g in got] == [(e[0], e[3], e[2], e[4]) for e in expect]
    # offsets: plane i starts where its first point is
    planes = np.array([g[0] - k0 for g in got])
    for i in range(offsets.size - 1):
        assert np.all(planes[offsets[i]:offsets[i + 1]] == i)


def test_split_pieces_cover_every_row_once_per_chunk():
    pieces = [Piece("a", 0, 5, 0, 0, 0), Piece("b", 2, 9, 5, 0, 1), Piece("a", 5, 4, 14, 1, 0)]
    chunks = split_pieces(pieces, 4, 18)
    assert [c for c, _ in chunks] == [0, 4, 8, 12, 16]
    seen = []
    for start, ps in chunks:
        for p in ps:
            assert start <= p.dst and p.dst + p.n <= start + 4
            seen += list(range(p.dst, p.dst + p.n))
    assert seen == list(range(18))


def test_the_pieces_of_a_plane_group_are_those_of_its_rows():
    from furnace_wall.pipeline.stages.sections import Writes

    rng = np.random.default_rng(11)
    jobs, results = [], []
    for t in range(9):
        counts = rng.integers(0, 6, size=12)
        jobs.append(TileJob(k=t // 3, tile=t % 3, c0=0, c1=1, columns=1))
        results.append(TileResult(f"s{t}", int(rng.integers(-2, 3)), counts.astype(np.int64), 10))
    _k0, offsets, pieces = layout(results, jobs)
    writes = Writes(None, None, [], 1, pieces)  # the circle fits' look-up, no store needed
    for p0 in range(offsets.size - 1):
        for p1 in range(p0 + 1, offsets.size):
            start, stop = int(offsets[p0]), int(offsets[p1])
            want = [p for p in pieces if start <= p.dst < stop]
            assert writes.pieces_of(start, stop) == want
            assert sum(p.n for p in want) == stop - start


def test_pieces_go_to_a_worker_and_back_unchanged():
    """The items the stage sends to its write tasks, as ``layout`` and ``split_pieces`` make
    them (a start and a ``Pieces`` table), through pickle and through Dask's own serialiser."""
    from distributed.protocol import deserialize, serialize

    rng = np.random.default_rng(4)
    jobs, results = [], []
    for t in range(6):
        jobs.append(TileJob(k=t // 2, tile=t % 2, c0=0, c1=1, columns=1))
        results.append(TileResult(f"sections-s{t}-c7", int(rng.integers(-2, 3)),
                                  rng.integers(0, 40, size=9).astype(np.int64), 10))
    _k0, offsets, pieces = layout(results, jobs)
    n_points = int(offsets[-1])
    items = split_pieces(pieces, 64, n_points)
    assert len(items) > 2 and all(isinstance(p, Pieces) for _, p in items)
    for start, table in items:
        for back in (pickle.loads(pickle.dumps((start, table))),
                     deserialize(*serialize((start, table)))):
            b_start, b_table = back
            assert b_start == start and isinstance(b_table, Pieces)
            assert b_table.keys == table.keys
            assert b_table.table.dtype == np.int64
            np.testing.assert_array_equal(b_table.table, table.table)
            assert list(b_table) == list(table)
    # the pieces of every chunk, read back, are the layout's rows
    rows = sorted(r for _, t in items for p in t for r in range(p.dst, p.dst + p.n))
    assert rows == list(range(n_points))


def naive_split(pieces, chunk_points, n_points):
    """Every piece's rows grouped by the chunk they fall in, one piece per chunk, appended to
    the chunk's list in input order."""
    out = [(c, []) for c in range(0, n_points, chunk_points)]
    for p in pieces:
        by_chunk = {}
        for row in range(p.dst, p.dst + p.n):
            by_chunk.setdefault(row // chunk_points, []).append(row)
        for c, rows in by_chunk.items():
            out[c][1].append(Piece(p.key, p.src + rows[0] - p.dst, len(rows), rows[0], p.plane,
                                   p.scan))
    return out


def test_split_pieces_matches_a_row_by_row_split():
    rng = np.random.default_rng(5)
    for _ in range(20):
        pieces, dst = [], 0
        for _ in range(int(rng.integers(1, 30))):
            n = int(rng.integers(1, 12))
            pieces.append(Piece(f"s{int(rng.integers(0, 4))}", int(rng.integers(0, 50)), n, dst,
                                int(rng.integers(0, 9)), int(rng.integers(0, 3))))
            dst += n
        chunk = int(rng.integers(1, 10))
        got = split_pieces(pieces, chunk, dst)
        want = naive_split(pieces, chunk, dst)
        assert [c for c, _ in got] == [c for c, _ in want]
        for (_, g), (_, w) in zip(got, want, strict=True):
            assert list(g) == w


def test_a_piece_table_is_the_sequence_of_its_pieces():
    pieces = [Piece("sections-s3-c7", 11, 5, 40_000_000_000, 812, 3), Piece("t", 0, 2, 5, 0, 0),
              Piece("sections-s3-c7", 16, 1, 7, 813, 3)]
    table = Pieces.of(pieces)
    assert len(table) == 3 and list(table) == pieces and table == pieces
    assert table[1] == pieces[1] and table[1:] == pieces[1:]
    assert len(table.keys) == 2  # each tile's key once
    back = pickle.loads(pickle.dumps(table))
    assert isinstance(back, Pieces) and back == pieces
    assert Pieces.of(table) is table
