"""No two tasks write the same chunk: the plan-time check and the stages' plans."""

from __future__ import annotations

import pytest

from furnace_wall.pipeline.plancheck import PlanError, check_disjoint
from furnace_wall.pipeline.stages.sections import split_pieces
from furnace_wall.pipeline.stages.staging import Piece


def test_whole_disjoint_chunks_pass():
    check_disjoint("t", [((0, 0), (4, 10)), ((4, 0), (8, 10)), ((8, 0), (9, 10))], (4, 10), (9, 10))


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
    pieces = [Piece("a", 0, 7, 0, 0, 0), Piece("b", 0, 9, 7, 1, 0)]
    out = split_pieces(pieces, 5, 16)
    check_disjoint("sections", [((s,), (min(s + 5, 16),)) for s, _ in out], (5,), (16,))
