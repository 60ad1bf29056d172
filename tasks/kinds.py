"""Segment kinds of a radius profile (paper Table 1): cylinder, cone and torus, with the
parameters of each and the integer codes the numba kernels' tables carry.

The one definition every module uses. A kind is a :class:`SegmentKind`, a ``StrEnum`` whose
value is the name a stored segment's ``type`` holds (so it compares equal to the strings read
from a store, and is written as one); numba kernels take the plain ints :data:`CYLINDER`,
:data:`CONE` and :data:`TORUS` (module globals, which numba compiles in as constants).
"""

from __future__ import annotations

from enum import StrEnum

__all__ = ["CONE", "CYLINDER", "KIND_CODES", "KIND_PARAMS", "SEGMENT_TYPES", "TORUS",
           "SegmentKind"]


class SegmentKind(StrEnum):
    """The kind of a segment, its value the stored ``type`` name."""

    CYLINDER = "cylinder"
    CONE = "cone"
    TORUS = "torus"

    @property
    def code(self) -> int:
        """The kind's code in the kernels' tables (0, 1, 2 in declaration order)."""
        return _ORDER.index(self)

    @property
    def params(self) -> tuple[str, ...]:
        """The kind's parameters, in the order the kernels' tables hold them."""
        return KIND_PARAMS[self]


_ORDER = tuple(SegmentKind)

#: the kernels' codes of the kinds
CYLINDER, CONE, TORUS = (k.code for k in _ORDER)

#: every segment type name, in code order
SEGMENT_TYPES: tuple[str, ...] = tuple(k.value for k in _ORDER)

#: the code of each segment type name
KIND_CODES: dict[str, int] = {k.value: k.code for k in _ORDER}

#: each kind's parameters (metres, but ``sign``, +1 or -1): a cone's radius at ``z_min`` then at
#: ``z_max``; a torus's tube centre (height, radius), tube radius and which half of the tube
#: is the wall
KIND_PARAMS: dict[str, tuple[str, ...]] = {
    SegmentKind.CYLINDER: ("radius",),
    SegmentKind.CONE: ("radius_bottom", "radius_top"),
    SegmentKind.TORUS: ("center_z", "center_r", "tube_radius", "sign"),
}
