"""No two tasks write the same chunk: the plan-time check and the stages' plans."""

from __future__ import annotations

import pytest

from furnace_wall.pipeline.plancheck import PlanError, check_disjoint, chunks_of
from furnace_wall.pipeline.stages.sections import split_pieces
from furnace_wall.pipeline.stages.staging import Piece


def test_whole_disjoint_chunks_pass():
    """A plan of whole chunks passes, and the same plan with one region one chunk longer (so
    two tasks share a chunk) does not: the check looks at the regions."""
    plan = [((0, 0), (4, 10)), ((4, 0), (8, 10)), ((8, 0), (9, 10))]
    assert check_disjoint("t", plan, (4, 10), (9, 10)) is None
    assert chunks_of(plan[2], (4, 10)) == {(2, 0)}  # a last, partial chunk is whole
    overlapping = [plan[0], ((0, 0), (8, 10)), plan[2]]
    with pytest.raises(PlanError, match=r"tasks 0 and 1 would both write chunk \(0, 0\)"):
        check_disjoint("t", overlapping, (4, 10), (9, 10))


@pytest.mark.parametrize(("regions", "fragment"), [
    ([((0,), (4,)), ((2,), (6,))], "not whole chunks"),
    ([((0,), (4,)), ((0,), (4,))], "both write chunk (0,)"),
    ([((0,), (8,)), ((4,), (8,))], "both write chunk (1,)"),
    ([((0,), (3,))], "not whole chunks"),
])
def test_overlapping_or_partial_plans_are_refused(regions, fragment):
    with pytest.raises(PlanError, match=fragment.replace("(", r"\(").replace(")", r"\)")):
        check_disjoint("t", regions, (4,), (10,))


def test_sections_output_plan_is_disjoint():
    """The sections stage's plan (one task per output chunk) passes the check, and covers each
    row once by an independent count; a plan that writes one chunk twice is refused."""
    pieces = [Piece("a", 0, 7, 0, 0, 0), Piece("b", 0, 9, 7, 1, 0)]
    out = split_pieces(pieces, 5, 16)
    regions = [((s,), (min(s + 5, 16),)) for s, _ in out]
    assert check_disjoint("sections", regions, (5,), (16,)) is None
    cover = [0] * 16
    for (a,), (b,) in regions:
        for row in range(a, b):
            cover[row] += 1
    assert cover == [1] * 16
    with pytest.raises(PlanError, match=r"both write chunk \(3,\)"):
        check_disjoint("sections", [*regions, regions[-1]], (5,), (16,))
