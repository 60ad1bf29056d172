"""Radius profiles R(z) made of cylinders, cones and tori (paper Table 1), as segments.

A segment is stored as a plain mapping (the store's ``segments`` attribute) with keys ``type``,
``z_min``, ``z_max`` (metres along the axis) and its parameters:

- ``cylinder``: ``radius``;
- ``cone``: ``radius_bottom`` (at ``z_min``) and ``radius_top`` (at ``z_max``);
- ``torus``: ``center_z``, ``center_r``, ``tube_radius`` and ``sign`` (+1 when the wall is the
  outer half of the tube, R = center_r + sqrt(tube^2 - (z - center_z)^2); -1 for the inner half).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from furnace_wall.tasks.kinds import KIND_PARAMS as _PARAMS
from furnace_wall.tasks.kinds import SEGMENT_TYPES, SegmentKind


@dataclass(frozen=True, slots=True)
class Segment:
    """One surface of revolution over ``z_min <= z < z_max`` (metres)."""

    type: str
    z_min: float
    z_max: float
    params: Mapping[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.type not in SEGMENT_TYPES:
            raise ValueError(f"segment type {self.type!r} is not one of {SEGMENT_TYPES}")
        if not self.z_max > self.z_min:
            raise ValueError(f"segment z range [{self.z_min}, {self.z_max}] is empty")
        missing = [k for k in _PARAMS[self.type] if k not in self.params]
        if missing:
            raise ValueError(f"{self.type} segment lacks parameters {missing}")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Segment:
        params = {k: float(d[k]) for k in _PARAMS[str(d["type"])] if k in d}
        return cls(str(d["type"]), float(d["z_min"]), float(d["z_max"]), params)

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"type": self.type, "z_min": self.z_min, "z_max": self.z_max}
        out.update({k: float(v) for k, v in self.params.items()})
        return out

    def radius(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """R(z) and dR/dz (metres, unitless) of this segment's surface, extended past its range."""
        z = np.asarray(z, dtype=np.float64)
        p = self.params
        if self.type == SegmentKind.CYLINDER:
            return np.full_like(z, p["radius"]), np.zeros_like(z)
        if self.type == SegmentKind.CONE:
            slope = (p["radius_top"] - p["radius_bottom"]) / (self.z_max - self.z_min)
            return p["radius_bottom"] + slope * (z - self.z_min), np.full_like(z, slope)
        a, zc, rc, s = p["tube_radius"], p["center_z"], p["center_r"], p["sign"]
        dz = np.clip(z - zc, -a * (1 - 1e-9), a * (1 - 1e-9))
        root = np.sqrt(a * a - dz * dz)
        return rc + s * root, -s * dz / root


def segments_from_dicts(items: Sequence[Mapping[str, Any]]) -> list[Segment]:
    """Parse and order a ``segments`` attribute (bottom to top)."""
    segs = sorted((Segment.from_dict(d) for d in items), key=lambda s: s.z_min)
    if not segs:
        raise ValueError("no segments")
    return segs


def profile_radius(segments: Sequence[Segment], z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R(z) and dR/dz of a whole profile; below the first and above the last segment the end
    segments are extended."""
    z = np.asarray(z, dtype=np.float64)
    idx = segment_index(segments, z)
    radius = np.empty_like(z)
    slope = np.empty_like(z)
    for k, seg in enumerate(segments):
        m = idx == k
        if np.any(m):
            radius[m], slope[m] = seg.radius(z[m])
    return radius, slope


def segment_index(segments: Sequence[Segment], z: np.ndarray) -> np.ndarray:
    """Index of the segment each z falls in (clamped to the first and last)."""
    bounds = np.array([s.z_max for s in segments[:-1]], dtype=np.float64)
    return np.searchsorted(bounds, np.asarray(z, dtype=np.float64), side="right")
