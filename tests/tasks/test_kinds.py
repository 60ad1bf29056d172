"""The segment kinds are defined once: the stored names, the kernels' codes and the parameters
every table and model reads agree."""

from __future__ import annotations

import json

import numpy as np
import pytest

from furnace_wall.tasks.kinds import CONE, CYLINDER, KIND_PARAMS, SEGMENT_TYPES, TORUS, SegmentKind
from furnace_wall.tasks.profile import Segment
from furnace_wall.tasks.surfaces.revolution import segment_table
from furnace_wall.tasks.surfaces.spline_basis import profile_table

SEGMENTS = [
    Segment("cylinder", 0.0, 1.0, {"radius": 5.0}),
    Segment("cone", 1.0, 2.0, {"radius_bottom": 5.0, "radius_top": 4.0}),
    Segment("torus", 2.0, 2.5, {"center_z": 2.0, "center_r": 3.0, "tube_radius": 1.0, "sign": 1.0}),
]


def test_kinds_are_the_stored_names_and_compare_equal_to_them():
    assert SEGMENT_TYPES == ("cylinder", "cone", "torus")
    assert [SegmentKind(s) for s in SEGMENT_TYPES] == list(SegmentKind)
    assert SegmentKind.TORUS == "torus" and {"torus": 1}[SegmentKind.TORUS] == 1
    assert json.loads(json.dumps({"type": SegmentKind.CONE})) == {"type": "cone"}
    assert (CYLINDER, CONE, TORUS) == tuple(k.code for k in SegmentKind) == (0, 1, 2)
    assert all(type(c) is int for c in (CYLINDER, CONE, TORUS))


@pytest.mark.parametrize("table", [segment_table, profile_table])
def test_the_kernels_tables_carry_each_kinds_code_and_parameters(table):
    tab = table(SEGMENTS) if table is profile_table else table(SEGMENTS, np.zeros((3, 2)))
    assert tab[:, 0].tolist() == [CYLINDER, CONE, TORUS]
    for row, seg in zip(tab, SEGMENTS, strict=True):
        names = KIND_PARAMS[seg.type]
        assert row[3:3 + len(names)].tolist() == [seg.params[n] for n in names]


def test_a_segment_needs_exactly_its_kinds_parameters():
    for seg in SEGMENTS:
        assert set(seg.params) == set(SegmentKind(seg.type).params)
        with pytest.raises(ValueError, match="lacks parameters"):
            Segment(seg.type, 0.0, 1.0, {})
    with pytest.raises(ValueError, match="not one of"):
        Segment("sphere", 0.0, 1.0, {})
