"""The simulated furnace wall: radius profile, as-built distortion and deterioration patches.

The wall lives in the map frame of :mod:`furnace_wall.tasks.frame` (theta, z, r about the true axis)::

    r_wall(theta, z) = R(z) + distortion(theta, z) + deterioration(theta, z)

- ``R(z)`` is the radius profile of :mod:`furnace_wall.tasks.profile` segments;
- the distortion is a sum of terms ``A sin(n theta + phi) sin(2 pi (z - z0) / L + psi)`` with a
  whole wave number ``n`` so the wall closes at theta = 0;
- the deterioration is a set of non-overlapping patches, positive = wearing (the wall farther
  from the axis), negative = scaffolding.

A patch is a rounded rectangle in (arc length s, z), where s = R(z) * dtheta is measured along the
circumference at the profile radius of its height and dtheta = theta - theta_c wrapped to
[-pi, pi). With u = s / half_width and v = (z - z_c) / half_height, a = max(|u| - 0.6, 0) / 0.4,
b = max(|v| - 0.6, 0) / 0.4 and rho = hypot(a, b), the depth is ``depth`` in the core
(|u|, |v| <= 0.6, the inner 60 % of each half-size) and ``depth * (1 + cos(pi rho)) / 2`` in the
taper (rho < 1), zero outside: the footprint is the core rectangle grown by 40 % of each half-size
with elliptical corners, so its area is ``width * height * (1 - 0.16 (1 - pi / 4))`` and its volume
``0.6374 * depth * width * height`` on a cylinder.

Two implementations of every function: vectorised numpy (the readable reference, used by the
evaluator through :func:`true_deterioration` and :func:`patch_masks`) and scalar numba versions
for the ray caster over one flat float64 buffer (``pack_wall(model).flat``), which also return
the partial derivatives of r_wall. The numba distortion takes its z factors from a cubic
Hermite table (5 cm nodes, error < 1e-9 m); :func:`wall_radius_jit` exposes the numba wall so
tests compare the two.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from furnace_wall.tasks._jit import ngjit
from furnace_wall.tasks.kinds import KIND_CODES as _SEGMENT_CODES
from furnace_wall.tasks.kinds import SEGMENT_TYPES, SegmentKind
from furnace_wall.tasks.profile import Segment, profile_radius, segments_from_dicts

#: full depth over this fraction of each half-size, a raised-cosine taper beyond
CORE_FRACTION = 0.6
_TAPER = 1.0 - CORE_FRACTION
#: node spacing of the tabulated distortion z factors, metres
_ZTAB_STEP_M = 0.05
#: patch boxes are grown by this much so a point near a footprint sees its curvature bound
BOX_MARGIN_M = 0.01
#: numeric integration grid (per axis) of the patch area and volume
_AREA_GRID = 800
#: the inspectors' repair depth (docs/design.md, defaults): truth.json also gives each patch's area
#: and volume past it (``area_past_repair_m2``, ``volume_past_repair_m3``), what regions measure
REPAIR_DEPTH_M = 0.05

#: columns of the packed segment array
SEG_COLS = 8
#: columns of the packed distortion array: A, n, cos(phi), sin(phi), kz, psi - kz * z0
DIST_COLS = 6
#: columns of the packed patch array (see :func:`pack_wall`)
PATCH_COLS = 12


# ---------------------------------------------------------------------------------------------
# model types


@dataclass(frozen=True, slots=True)
class DistortionTerm:
    """One term ``amplitude_m * sin(waves_theta * theta + phase_theta_rad)
    * sin(2 pi (z - z_origin_m) / wavelength_z_m + phase_z_rad)`` (metres, radians)."""

    amplitude_m: float
    waves_theta: int
    phase_theta_rad: float
    wavelength_z_m: float
    phase_z_rad: float

    def __post_init__(self) -> None:
        if int(self.waves_theta) != self.waves_theta:
            raise ValueError(f"waves_theta {self.waves_theta!r} is not a whole number")
        if not (np.isfinite(self.wavelength_z_m) and self.wavelength_z_m > 0):
            raise ValueError(f"wavelength_z_m {self.wavelength_z_m!r} is not a positive length")

    def to_dict(self) -> dict[str, Any]:
        return {
            "amplitude_m": float(self.amplitude_m),
            "waves_theta": int(self.waves_theta),
            "phase_theta_rad": float(self.phase_theta_rad),
            "wavelength_z_m": float(self.wavelength_z_m),
            "phase_z_rad": float(self.phase_z_rad),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> DistortionTerm:
        return cls(float(d["amplitude_m"]), int(d["waves_theta"]), float(d["phase_theta_rad"]),
                   float(d["wavelength_z_m"]), float(d["phase_z_rad"]))


@dataclass(frozen=True, slots=True)
class Distortion:
    """The as-built distortion: a sum of :class:`DistortionTerm` (metres, radial)."""

    terms: tuple[DistortionTerm, ...] = ()
    z_origin_m: float = 0.0
    description: str = ""

    @property
    def max_abs_m(self) -> float:
        """An upper bound of |distortion| (the sum of the amplitudes)."""
        return float(sum(abs(t.amplitude_m) for t in self.terms))

    def to_dict(self) -> dict[str, Any]:
        return {
            "model": "sum of A sin(n theta + phi) sin(2 pi (z - z_origin_m) / L + psi)",
            "z_origin_m": float(self.z_origin_m),
            "terms": [t.to_dict() for t in self.terms],
            "max_abs_m": self.max_abs_m,
            "description": self.description,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Distortion:
        return cls(tuple(DistortionTerm.from_dict(t) for t in d.get("terms", ())),
                   float(d.get("z_origin_m", 0.0)), str(d.get("description", "")))


@dataclass(frozen=True, slots=True)
class Patch:
    """A deterioration patch: centre (theta_rad, z_m), size along the circumference and the
    axis (metres), depth (metres, > 0) and sign (+1 wearing, -1 scaffolding)."""

    id: int
    sign: int
    theta_rad: float
    z_m: float
    width_m: float
    height_m: float
    depth_m: float

    def __post_init__(self) -> None:
        if self.sign not in (1, -1):
            raise ValueError(f"patch {self.id}: sign {self.sign!r} is not +1 or -1")
        if not (self.width_m > 0 and self.height_m > 0 and self.depth_m > 0):
            raise ValueError(f"patch {self.id}: width, height and depth must be > 0, got "
                             f"{self.width_m!r}, {self.height_m!r}, {self.depth_m!r}")

    @property
    def kind(self) -> str:
        return "wearing" if self.sign > 0 else "scaffolding"

    def to_dict(self, segments: Sequence[Segment],
                distortion: Distortion | None = None) -> dict[str, Any]:
        """The truth.json record, with area_m2 and volume_m3 (whole footprint on the profile
        surface) and the area and volume past the repair depth on the distorted wall, integrated
        numerically (:func:`patch_area_volume`)."""
        area, volume = patch_area_volume(self, segments)
        area_past, volume_past = patch_area_volume(self, segments, REPAIR_DEPTH_M, distortion)
        return {
            "id": int(self.id),
            "kind": self.kind,
            "sign": int(self.sign),
            "theta_rad": float(self.theta_rad),
            "z_m": float(self.z_m),
            "width_m": float(self.width_m),
            "height_m": float(self.height_m),
            "depth_m": float(self.depth_m),
            "area_m2": area,
            "volume_m3": volume,
            "area_past_repair_m2": area_past,
            "volume_past_repair_m3": volume_past,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Patch:
        return cls(int(d["id"]), int(d["sign"]), float(d["theta_rad"]), float(d["z_m"]),
                   float(d["width_m"]), float(d["height_m"]), float(d["depth_m"]))


@dataclass(frozen=True, slots=True)
class WallModel:
    """Profile segments (bottom to top), distortion and patches of one simulated wall."""

    segments: tuple[Segment, ...]
    distortion: Distortion
    patches: tuple[Patch, ...]

    @classmethod
    def from_truth(cls, truth: Mapping[str, Any]) -> WallModel:
        """Rebuild the wall from a ``truth.json`` mapping."""
        return cls(tuple(segments_from_dicts(truth["segments"])),
                   Distortion.from_dict(truth.get("distortion", {})),
                   tuple(Patch.from_dict(p) for p in truth.get("patches", ())))

    def truth_parts(self) -> dict[str, Any]:
        """The ``segments``, ``distortion`` and ``patches`` entries of ``truth.json``."""
        return {
            "segments": [s.to_dict() for s in self.segments],
            "distortion": self.distortion.to_dict(),
            "patches": [p.to_dict(self.segments, self.distortion) for p in self.patches],
        }


def as_model(model: WallModel | Mapping[str, Any]) -> WallModel:
    """A :class:`WallModel` from itself or from a truth mapping."""
    return model if isinstance(model, WallModel) else WallModel.from_truth(model)


# ---------------------------------------------------------------------------------------------
# numpy reference


def _wrap_pi(a: np.ndarray) -> np.ndarray:
    return np.mod(a + np.pi, 2.0 * np.pi) - np.pi


def _taper_weight(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Patch profile weight in [0, 1] at normalised coordinates (u, v)."""
    a = np.maximum(np.abs(u) - CORE_FRACTION, 0.0) / _TAPER
    b = np.maximum(np.abs(v) - CORE_FRACTION, 0.0) / _TAPER
    rho = np.hypot(a, b)
    return np.where(rho < 1.0, 0.5 * (1.0 + np.cos(np.pi * np.minimum(rho, 1.0))), 0.0)


def _patch_uv(patch: Patch, theta: np.ndarray, z: np.ndarray,
              radius: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    s = radius * _wrap_pi(theta - patch.theta_rad)
    return s / (0.5 * patch.width_m), (z - patch.z_m) / (0.5 * patch.height_m)


def distortion_radius(theta_rad: np.ndarray, z_m: np.ndarray, distortion: Distortion) -> np.ndarray:
    """The as-built distortion (metres, radial) at map-frame points.

    Parameters
    ----------
    theta_rad, z_m : array_like
        Map-frame angle (radians) and height along the axis (metres), broadcastable.
    distortion : Distortion
        The distortion terms.

    Returns
    -------
    numpy.ndarray
        Radial offset from the profile in metres.
    """
    theta, z = np.broadcast_arrays(np.asarray(theta_rad, np.float64), np.asarray(z_m, np.float64))
    out = np.zeros(theta.shape)
    for t in distortion.terms:
        out += _theta_factor(t, theta) * _z_factor(t, z, distortion.z_origin_m)
    return out


def _theta_factor(t: DistortionTerm, theta: np.ndarray) -> np.ndarray:
    """A term's amplitude times its sine in theta."""
    return t.amplitude_m * np.sin(t.waves_theta * theta + t.phase_theta_rad)


def _z_factor(t: DistortionTerm, z: np.ndarray, z_origin_m: float) -> np.ndarray:
    """A term's sine in z."""
    return np.sin(2.0 * np.pi / t.wavelength_z_m * (z - z_origin_m) + t.phase_z_rad)


def deterioration_radius(theta_rad: np.ndarray, z_m: np.ndarray, model: WallModel) -> np.ndarray:
    """Signed deterioration depth (metres; > 0 wearing, < 0 scaffolding) at map-frame points."""
    theta, z = np.broadcast_arrays(np.asarray(theta_rad, np.float64), np.asarray(z_m, np.float64))
    out = np.zeros(theta.shape)
    if not model.patches:
        return out
    for p in model.patches:
        sel = np.abs(z - p.z_m) < 0.5 * p.height_m
        if not np.any(sel):
            continue
        th, zz = theta[sel], z[sel]
        radius, _ = profile_radius(model.segments, zz)
        u, v = _patch_uv(p, th, zz, radius)
        out[sel] += p.sign * p.depth_m * _taper_weight(u, v)
    return out


def wall_radius(theta_rad: np.ndarray, z_m: np.ndarray,
                model: WallModel | Mapping[str, Any]) -> np.ndarray:
    """The true wall radius r_wall(theta, z) = R(z) + distortion + deterioration (metres).

    Parameters
    ----------
    theta_rad, z_m : array_like
        Map-frame points (radians, metres along the axis), broadcastable.
    model : WallModel or mapping
        The wall, or a ``truth.json`` mapping.

    Returns
    -------
    numpy.ndarray
        Distance of the wall from the true axis, metres.
    """
    model = as_model(model)
    theta, z = np.broadcast_arrays(np.asarray(theta_rad, np.float64), np.asarray(z_m, np.float64))
    radius, _ = profile_radius(model.segments, z)
    return (radius + distortion_radius(theta, z, model.distortion)
            + deterioration_radius(theta, z, model))


def true_deterioration(theta_rad: np.ndarray, z_m: np.ndarray,
                       truth: WallModel | Mapping[str, Any]) -> np.ndarray:
    """The true signed deterioration depth at map-frame points (the map an ideal method gives).

    Parameters
    ----------
    theta_rad, z_m : array_like
        Map-frame angle (radians) and height ``z = q . direction`` (metres) of the truth axis.
    truth : mapping or WallModel
        ``Simulation.truth`` (or the contents of ``truth.json``).

    Returns
    -------
    numpy.ndarray
        Depth in metres, > 0 wearing, < 0 scaffolding, 0 on healthy wall.
    """
    return deterioration_radius(theta_rad, z_m, as_model(truth))


def patch_masks(theta_rad: np.ndarray, z_m: np.ndarray,
                truth: WallModel | Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """Which patch each map-frame point falls in, and whether in its core.

    Parameters
    ----------
    theta_rad, z_m : array_like
        Map-frame points (radians, metres), broadcastable.
    truth : mapping or WallModel
        ``Simulation.truth`` or a wall model.

    Returns
    -------
    index : numpy.ndarray of int32
        Position of the patch in ``truth["patches"]`` (equal to its ``id``), -1 outside every
        patch footprint (where the depth is 0).
    core : numpy.ndarray of bool
        True inside a patch's core (full depth: the inner 60 % of each half-size).
    """
    model = as_model(truth)
    theta, z = np.broadcast_arrays(np.asarray(theta_rad, np.float64), np.asarray(z_m, np.float64))
    index = np.full(theta.shape, -1, dtype=np.int32)
    core = np.zeros(theta.shape, dtype=bool)
    for k, p in enumerate(model.patches):
        sel = np.abs(z - p.z_m) < 0.5 * p.height_m
        if not np.any(sel):
            continue
        radius, _ = profile_radius(model.segments, z[sel])
        u, v = _patch_uv(p, theta[sel], z[sel], radius)
        inside = _taper_weight(u, v) > 0.0
        sub = index[sel]
        sub[inside] = k
        index[sel] = sub
        sub_core = core[sel]
        sub_core |= (np.abs(u) <= CORE_FRACTION) & (np.abs(v) <= CORE_FRACTION)
        core[sel] = sub_core
    return index, core


def _distorted_walls(segments: Sequence[Segment], distortion: Distortion, theta: np.ndarray,
                     z: np.ndarray, ht: float, hz: float) -> tuple[np.ndarray, ...]:
    """R(z) + distortion_radius at (theta, z), (theta +- ht, z) and (theta, z +- hz), for a grid
    ``theta`` of shape (m, n) and its column heights ``z`` of shape (n,): equal bit for bit to
    :func:`distortion_radius` and :func:`~furnace_wall.tasks.profile.profile_radius` on the broadcast grids,
    with each sine of theta taken once and each of z once a column."""
    thetas = (theta, theta + ht, theta - ht)
    heights = (z, z + hz, z - hz)
    radii = [profile_radius(segments, h)[0][None, :] for h in heights]
    sums = [np.zeros(theta.shape) for _ in range(5)]
    for t in distortion.terms:
        s_t = [_theta_factor(t, th) for th in thetas]
        s_z = [_z_factor(t, h, distortion.z_origin_m)[None, :] for h in heights]
        # (theta, z), (theta + ht, z), (theta - ht, z), (theta, z + hz), (theta, z - hz)
        for out, (i, j) in zip(sums, ((0, 0), (1, 0), (2, 0), (0, 1), (0, 2)), strict=True):
            out += s_t[i] * s_z[j]
    return tuple(radii[j] + out for out, j in zip(sums, (0, 0, 0, 1, 2), strict=True))


def patch_area_volume(patch: Patch, segments: Sequence[Segment], min_depth_m: float = 0.0,
                      distortion: Distortion | None = None) -> tuple[float, float]:
    """Area (m^2) and volume (m^3) of a patch on the undeteriorated wall, integrated numerically
    (midpoint rule over the patch's (s, z) box).

    Without ``distortion`` the wall is the profile surface r = R(z), surface element
    sqrt(1 + R'(z)^2) ds dz. With it the wall is W = R(z) + distortion(theta, z), surface
    element (W / R) f ds dz with f = sqrt(1 + W_z^2 + (W_theta / W)^2), and a radial depth D
    reads D / f along the wall's normal, as the maps measure it.

    With ``min_depth_m = 0`` this is the whole footprint. With a repair depth ``min_depth_m > 0``
    it is the part of the patch at least that deep along the normal and the material in that
    part: what a region of pixels past that depth measures on a noiseless map (0, 0 for a patch
    shallower than the depth).
    """
    if not (np.isfinite(min_depth_m) and min_depth_m >= 0.0):
        raise ValueError(f"min_depth_m {min_depth_m!r} is not a non-negative depth")
    n = _AREA_GRID
    g = -1.0 + (np.arange(n) + 0.5) * (2.0 / n)
    hw, hh = 0.5 * patch.width_m, 0.5 * patch.height_m
    z = patch.z_m + hh * g
    radius, slope = profile_radius(segments, z)
    w = _taper_weight(g[:, None], g[None, :])              # (s, z)
    cell = (2.0 * hw / n) * (2.0 * hh / n)
    if distortion is None or not distortion.terms:
        factor = np.broadcast_to(np.sqrt(1.0 + slope**2)[None, :], w.shape)
        element = factor
    else:
        theta = patch.theta_rad + (hw * g)[:, None] / radius[None, :]
        ht, hz = 1e-5, 1e-4
        # W and its central differences in theta and z. The z factors of the distortion's terms
        # and R(z) depend on the column only: taken on the n heights and broadcast (the same
        # values, bit for bit, as on the whole grid, with 3 sines a term a cell, not 10)
        wv, w_tp, w_tm, w_zp, w_zm = _distorted_walls(segments, distortion, theta, z, ht, hz)
        w_t = (w_tp - w_tm) / (2 * ht)
        w_z = (w_zp - w_zm) / (2 * hz)
        factor = np.sqrt(1.0 + w_z**2 + (w_t / wv) ** 2)
        element = wv / radius[None, :] * factor
    depth = w * patch.depth_m / factor
    inside = (w > 0.0) if min_depth_m == 0.0 else (depth >= min_depth_m)
    area = float(np.sum(inside * element) * cell)
    volume = float(np.sum(depth * inside * element) * cell)
    return area, volume


# ---------------------------------------------------------------------------------------------
# numba versions over one flat parameter buffer

# The kernels take the whole wall as ONE float64 array ``W`` (a call passing several arrays
# costs more than the arithmetic of these small functions). Header slots:
H_NSEG, H_OSEG, H_NDIST, H_ODIST, H_NNODE, H_OZTAB, H_Z0, H_INVH, H_H = range(9)
H_NPATCH, H_OPATCH, H_MAXIN, H_MAXOUT, H_SLOPED, H_SLOPEP, H_CURVD = range(9, 16)
H_NCELL, H_OCELL, H_CELLZ0, H_CELLINV, H_CELLW, H_RPMAX = range(16, 22)
HEADER = 24
#: height of the cells that list the patches reaching into them, metres
_CELL_M = 0.25


class WallArrays(NamedTuple):
    """A wall as float64 arrays for numba kernels (see :func:`pack_wall`); ``flat`` holds
    them all behind a header for the kernels."""

    seg: np.ndarray       # (n_seg, SEG_COLS): code, z_min, z_max, p0..p3, max |R''|
    dist: np.ndarray      # (n_term, DIST_COLS), sorted by n
    ztab: np.ndarray      # (n_node, n_term, 2): A sin(kz z + psi) and its d/dz at the nodes
    zgrid: np.ndarray     # (3,): first node z, 1 / spacing, spacing
    patches: np.ndarray   # (n_patch, PATCH_COLS), sorted by z_lo
    max_in_m: float       # bound of -(distortion + deterioration): how far the wall comes in
    max_out_m: float      # bound of +(distortion + deterioration): how far it goes out
    slope_distortion: float  # bound of |d distortion / dt| along a unit-speed ray in the shell
    slope_patch: float       # the same for the steepest patch
    curv_distortion: float   # bound of |d2 (rho - distortion) / dt2| along a ray in the shell
    flat: np.ndarray         # everything above in one buffer (header slots H_*)


def _flatten(seg: np.ndarray, dist: np.ndarray, ztab: np.ndarray, zgrid: np.ndarray,
             patches: np.ndarray, bounds: tuple[float, ...]) -> np.ndarray:
    """One buffer: header, segments, distortion, z table, patches and the z cells listing
    the patches whose (grown) z range reaches into each cell."""
    z0 = seg[0, 1] - 1.0
    n_cell = max(1, int(np.ceil((seg[-1, 2] + 1.0 - z0) / _CELL_M)))
    lists: list[list[int]] = [[] for _ in range(n_cell)]
    for k in range(patches.shape[0]):
        lo = int(np.floor((patches[k, 7] - 2 * BOX_MARGIN_M - z0) / _CELL_M))
        hi = int(np.floor((patches[k, 8] + 2 * BOX_MARGIN_M - z0) / _CELL_M))
        for c in range(max(lo, 0), min(hi, n_cell - 1) + 1):
            lists[c].append(k)
    width = 1 + max((len(x) for x in lists), default=0)
    cells = np.full((n_cell, width), -1.0)
    for c, items in enumerate(lists):
        cells[c, 0] = len(items)
        cells[c, 1:1 + len(items)] = items
    parts = [seg.ravel(), dist.ravel(), ztab.ravel(), patches.ravel(), cells.ravel()]
    offsets = np.cumsum([HEADER] + [x.size for x in parts])
    head = np.zeros(HEADER)
    head[H_NSEG], head[H_OSEG] = seg.shape[0], offsets[0]
    head[H_NDIST], head[H_ODIST] = dist.shape[0], offsets[1]
    head[H_NNODE], head[H_OZTAB] = ztab.shape[0], offsets[2]
    head[H_Z0], head[H_INVH], head[H_H] = zgrid
    head[H_NPATCH], head[H_OPATCH] = patches.shape[0], offsets[3]
    head[H_MAXIN:H_CURVD + 1] = bounds
    head[H_NCELL], head[H_OCELL], head[H_CELLZ0] = n_cell, offsets[4], z0
    head[H_CELLINV], head[H_CELLW] = 1.0 / _CELL_M, width
    z_all = np.linspace(seg[0, 1], seg[-1, 2], 20001)
    head[H_RPMAX] = float(np.max(np.abs(profile_radius(
        [Segment(_SEGMENT_NAMES[int(r[0])], r[1], r[2], _segment_params(r)) for r in seg],
        z_all)[1])))
    return np.concatenate([head, *parts])


_SEGMENT_NAMES = dict(enumerate(SEGMENT_TYPES))


def _segment_params(row: np.ndarray) -> dict[str, float]:
    kind = _SEGMENT_NAMES[int(row[0])]
    if kind == SegmentKind.CYLINDER:
        return {"radius": row[3]}
    if kind == SegmentKind.CONE:
        return {"radius_bottom": row[3], "radius_top": row[4]}
    return {"center_z": row[3], "center_r": row[4], "tube_radius": row[5], "sign": row[6]}


def pack_wall(model: WallModel | Mapping[str, Any]) -> WallArrays:
    """Flatten a wall for the numba kernels.

    Segment rows: ``code`` (0 cylinder, 1 cone, 2 torus), ``z_min``, ``z_max``, the parameters
    (cylinder: radius; cone: radius_bottom, radius_top; torus: center_z, center_r,
    tube_radius, sign) and a bound of |R''| on the segment. Distortion rows: amplitude, n,
    cos(phi), sin(phi), kz = 2 pi / L and psi - kz z0. Patch rows: theta_c, cos(theta_c),
    sin(theta_c), z_c, half width, half height, signed depth, z_lo, z_hi, cos of the largest
    |dtheta| inside the patch, bounds of the first and second derivative along a ray.

    The derivative bounds hold along unit-speed rays in the shell between R - max_in and
    R + max_out (distance rho from the axis >= rho_min): with theta' <= 1 / rho and
    |theta''| <= 2 / rho^2 along a line, a term with |d/dtheta| <= a, |d/dz| <= b and second
    derivatives bounded likewise gives |d/dt| <= hypot(a / rho, b) and
    |d2/dt2| <= (a' / rho + b')^2 + 2 a / rho^2.
    """
    model = as_model(model)
    segs = model.segments
    seg = np.zeros((len(segs), SEG_COLS))
    for k, sg in enumerate(segs):
        p = sg.params
        curv = 0.0
        if sg.type == SegmentKind.CYLINDER:
            vals = (p["radius"], 0.0, 0.0, 0.0)
        elif sg.type == SegmentKind.CONE:
            vals = (p["radius_bottom"], p["radius_top"], 0.0, 0.0)
        else:
            vals = (p["center_z"], p["center_r"], p["tube_radius"], p["sign"])
            a = p["tube_radius"]
            dz = min(max(abs(sg.z_min - p["center_z"]), abs(sg.z_max - p["center_z"])),
                     a * (1 - 1e-9))
            curv = a * a / (a * a - dz * dz) ** 1.5
        seg[k] = (_SEGMENT_CODES[sg.type], sg.z_min, sg.z_max, *vals, curv)

    d = model.distortion
    amp = d.max_abs_m
    max_in = max((q.depth_m for q in model.patches if q.sign < 0), default=0.0) + amp
    max_out = max((q.depth_m for q in model.patches if q.sign > 0), default=0.0) + amp
    z_all = np.linspace(segs[0].z_min, segs[-1].z_max, 4001)
    r_min_wall = float(np.min(profile_radius(segs, z_all)[0]))
    rho_min = max(r_min_wall - max_in, 1e-3 * r_min_wall)

    terms = sorted(d.terms, key=lambda t: t.waves_theta)
    if any(t.waves_theta < 0 for t in terms):
        raise ValueError("distortion wave numbers must be >= 0 (use the phase for the sign)")
    dist = np.zeros((len(terms), DIST_COLS))
    dist_slope = 0.0
    dist_curv = 1.0 / rho_min                       # rho'' <= 1 / rho along a line
    for k, t in enumerate(terms):
        kz = 2.0 * np.pi / t.wavelength_z_m
        dist[k] = (t.amplitude_m, t.waves_theta, np.cos(t.phase_theta_rad),
                   np.sin(t.phase_theta_rad), kz, t.phase_z_rad - kz * d.z_origin_m)
        a = abs(t.amplitude_m)
        n = t.waves_theta
        dist_slope += a * np.hypot(n / rho_min, kz)
        dist_curv += a * (n / rho_min + kz) ** 2 + 2.0 * a * n / rho_min**2

    # the z factors tabulated every 5 cm over the wall and 1 m beyond
    z_lo = segs[0].z_min - 1.0
    n_node = int(np.ceil((segs[-1].z_max + 1.0 - z_lo) / _ZTAB_STEP_M)) + 1
    nodes = z_lo + _ZTAB_STEP_M * np.arange(n_node)
    ztab = np.zeros((n_node, len(terms), 2))
    for k in range(len(terms)):
        arg = dist[k, 4] * nodes + dist[k, 5]
        ztab[:, k, 0] = dist[k, 0] * np.sin(arg)
        ztab[:, k, 1] = dist[k, 0] * dist[k, 4] * np.cos(arg)
    zgrid = np.array([z_lo, 1.0 / _ZTAB_STEP_M, _ZTAB_STEP_M])

    order = sorted(range(len(model.patches)),
                   key=lambda i: model.patches[i].z_m - 0.5 * model.patches[i].height_m)
    patches = np.zeros((len(order), PATCH_COLS))
    patch_slope = 0.0
    for row, i in enumerate(order):
        p = model.patches[i]
        hw, hh = 0.5 * p.width_m, 0.5 * p.height_m
        zz = np.linspace(p.z_m - hh, p.z_m + hh, 257)
        radius, slope = profile_radius(segs, zz)
        r_min = float(np.min(radius)) * (1.0 - 1e-6)
        r_max = float(np.max(radius))
        dth_max = (hw + BOX_MARGIN_M) / r_min
        cos_max = -2.0 if dth_max >= np.pi else np.cos(dth_max) - 1e-12
        # w(rho(a, b)) has |dw/d(a, b)| <= pi / 2 and |Hessian| <= pi^2, with
        # a = (|u| - 0.6) / 0.4, u = R(z) dtheta / hw and b = (|v| - 0.6) / 0.4,
        # v = (z - z_c) / hh; along the ray |a'| <= R / (0.4 hw rho) + |R'| / (0.4 R) (u moves
        # with z through R on a cone or torus) and |b'| <= 1 / (0.4 hh)
        rp = float(np.max(np.abs(slope)))
        ga = r_max / (_TAPER * hw * rho_min) + rp / (_TAPER * r_min)
        gb = 1.0 / (_TAPER * hh)
        depth = p.depth_m
        grad = depth * 0.5 * np.pi * (ga + gb)
        curv = 1.2 * depth * (np.pi**2 * (ga + gb) ** 2
                              + 0.5 * np.pi * 2.0 * r_max / (_TAPER * hw * rho_min**2)
                              + np.pi * rp / (_TAPER * hw * rho_min))
        patch_slope = max(patch_slope, grad)
        patches[row] = (p.theta_rad, np.cos(p.theta_rad), np.sin(p.theta_rad), p.z_m, hw, hh,
                        p.sign * depth, p.z_m - hh, p.z_m + hh, cos_max, grad, curv)
    flat = _flatten(seg, dist, ztab, zgrid, patches,
                    (max_in, max_out, dist_slope, patch_slope, dist_curv))
    return WallArrays(seg, dist, ztab, zgrid, patches, float(max_in), float(max_out),
                      float(dist_slope), float(patch_slope), float(dist_curv), flat)


@ngjit
def _segment_at(z, W):  # pragma: no cover - compiled
    """Index of the segment holding z (as ``furnace_wall.tasks.profile.segment_index``)."""
    n = int(W[H_NSEG])
    o = int(W[H_OSEG]) + 2
    k = 0
    while k < n - 1 and z >= W[o + k * SEG_COLS]:
        k += 1
    return k


@ngjit
def _segment_radius(k, z, W):  # pragma: no cover - compiled
    """R(z) and dR/dz of segment k, extended past its range."""
    o = int(W[H_OSEG]) + k * SEG_COLS
    code = W[o]
    if code == 0.0:
        return W[o + 3], 0.0
    if code == 1.0:
        slope = (W[o + 4] - W[o + 3]) / (W[o + 2] - W[o + 1])
        return W[o + 3] + slope * (z - W[o + 1]), slope
    zc = W[o + 3]
    rc = W[o + 4]
    a = W[o + 5]
    s = W[o + 6]
    lim = a * (1.0 - 1e-9)
    dz = z - zc
    if dz > lim:
        dz = lim
    elif dz < -lim:
        dz = -lim
    root = np.sqrt(a * a - dz * dz)
    return rc + s * root, -s * dz / root


@ngjit
def _segment_curv(k, W):  # pragma: no cover - compiled
    """Bound of |R''| on segment k."""
    return W[int(W[H_OSEG]) + k * SEG_COLS + 7]


@ngjit
def _profile_nb(z, W):  # pragma: no cover - compiled
    """R(z) and dR/dz of the whole profile."""
    return _segment_radius(_segment_at(z, W), z, W)


@ngjit
def _distortion_nb(c, s, z, W):  # pragma: no cover - compiled
    """Distortion and its derivatives (d/dtheta, d/dz) at cos(theta) = c, sin(theta) = s.

    The z factors A sin(kz z + psi) come from the cubic Hermite table (values and derivatives
    at nodes 5 cm apart; error ~ h^4 kz^4 A / 384, below 1e-9 m), exact trigonometry outside
    it. Terms are sorted by n so cos(n theta), sin(n theta) advance by complex products.
    """
    n_terms = int(W[H_NDIST])
    if n_terms == 0:
        return 0.0, 0.0, 0.0
    od = int(W[H_ODIST])
    u = (z - W[H_Z0]) * W[H_INVH]
    i = int(np.floor(u)) if u > -1.0 else -1
    tabulated = 0 <= i < int(W[H_NNODE]) - 1
    h = W[H_H]
    h00 = h10 = h01 = h11 = d00 = d10 = d01 = d11 = 0.0
    ot = int(W[H_OZTAB]) + i * n_terms * 2
    step = n_terms * 2
    if tabulated:
        t = u - i
        t2 = t * t
        t3 = t2 * t
        h00 = 2.0 * t3 - 3.0 * t2 + 1.0
        h10 = (t3 - 2.0 * t2 + t) * h
        h01 = 3.0 * t2 - 2.0 * t3
        h11 = (t3 - t2) * h
        d00 = 6.0 * (t2 - t) / h
        d10 = 3.0 * t2 - 4.0 * t + 1.0
        d01 = -d00
        d11 = 3.0 * t2 - 2.0 * t
    val = 0.0
    d_th = 0.0
    d_z = 0.0
    cn = 1.0
    sn = 0.0
    npow = 0
    for k in range(n_terms):
        o = od + k * DIST_COLS
        n = int(W[o + 1])
        while npow < n:
            tmp = cn * c - sn * s
            sn = sn * c + cn * s
            cn = tmp
            npow += 1
        sa = sn * W[o + 2] + cn * W[o + 3]       # sin(n theta + phi)
        ca = cn * W[o + 2] - sn * W[o + 3]       # cos(n theta + phi)
        if tabulated:
            q = ot + 2 * k
            zk = h00 * W[q] + h10 * W[q + 1] + h01 * W[q + step] + h11 * W[q + step + 1]
            zd = d00 * W[q] + d10 * W[q + 1] + d01 * W[q + step] + d11 * W[q + step + 1]
        else:
            arg = W[o + 4] * z + W[o + 5]
            zk = W[o] * np.sin(arg)
            zd = W[o] * W[o + 4] * np.cos(arg)
        val += sa * zk
        d_th += n * ca * zk
        d_z += sa * zd
    return val, d_th, d_z


@ngjit
def _patch_cell(z, W):  # pragma: no cover - compiled
    """Offset of the z cell listing the patches near z (its first slot is the count), -1 when
    z is outside the cells."""
    c = int(np.floor((z - W[H_CELLZ0]) * W[H_CELLINV])) if z > W[H_CELLZ0] else -1
    if c < 0 or c >= int(W[H_NCELL]):
        return -1
    return int(W[H_OCELL]) + c * int(W[H_CELLW])


@ngjit
def _patch_nb(c, s, z, radius, slope, W):  # pragma: no cover - compiled
    """Signed patch depth, its derivatives (d/dtheta, d/dz) and the curvature bound of the
    patch whose box (grown by BOX_MARGIN_M) holds the point (0 if none); patches do not overlap, so
    the first footprint holding the point decides."""
    oc = _patch_cell(z, W)
    if oc < 0:
        return 0.0, 0.0, 0.0, 0.0
    op = int(W[H_OPATCH])
    for m in range(int(W[oc])):
        o = op + int(W[oc + 1 + m]) * PATCH_COLS
        if z <= W[o + 7] - BOX_MARGIN_M or z >= W[o + 8] + BOX_MARGIN_M:
            continue
        dot = c * W[o + 1] + s * W[o + 2]
        if dot < W[o + 9]:
            continue
        curv = W[o + 11]
        cross = s * W[o + 1] - c * W[o + 2]
        dth = np.arctan2(cross, dot)
        hw = W[o + 4]
        hh = W[o + 5]
        u = radius * dth / hw
        v = (z - W[o + 3]) / hh
        au = abs(u)
        av = abs(v)
        if au >= 1.0 or av >= 1.0:
            return 0.0, 0.0, 0.0, curv
        a = au - CORE_FRACTION
        b = av - CORE_FRACTION
        a = a / _TAPER if a > 0.0 else 0.0
        b = b / _TAPER if b > 0.0 else 0.0
        rr = a * a + b * b
        depth = W[o + 6]
        if rr == 0.0:
            return depth, 0.0, 0.0, curv
        if rr >= 1.0:
            return 0.0, 0.0, 0.0, curv
        rho = np.sqrt(rr)
        w = 0.5 * (1.0 + np.cos(np.pi * rho))
        dw_drho = -0.5 * np.pi * np.sin(np.pi * rho)
        # drho/du = (a / rho) * sign(u) / 0.4, drho/dv likewise
        dr_du = (a / rho) / _TAPER * (1.0 if u > 0 else -1.0)
        dr_dv = (b / rho) / _TAPER * (1.0 if v > 0 else -1.0)
        du_dth = radius / hw
        du_dz = slope * dth / hw
        dv_dz = 1.0 / hh
        g = depth * dw_drho
        return depth * w, g * dr_du * du_dth, g * (dr_du * du_dz + dr_dv * dv_dz), curv
    return 0.0, 0.0, 0.0, 0.0


@ngjit
def _wall_nb(c, s, z, W):  # pragma: no cover - compiled
    """r_wall, its derivatives (d/dtheta in metres per radian, d/dz), the profile radius R(z)
    and the curvature bound of a patch near the point, at cos(theta), sin(theta) and z."""
    radius, slope = _profile_nb(z, W)
    dv, dv_th, dv_z = _distortion_nb(c, s, z, W)
    pv, pv_th, pv_z, curv = _patch_nb(c, s, z, radius, slope, W)
    return radius + dv + pv, dv_th + pv_th, slope + dv_z + pv_z, radius, curv


@ngjit
def _wall_many(theta, z, W, r, r_th, r_z, det):  # pragma: no cover - compiled
    for i in range(theta.shape[0]):
        c = np.cos(theta[i])
        s = np.sin(theta[i])
        radius, slope = _profile_nb(z[i], W)
        pv, _, _, _ = _patch_nb(c, s, z[i], radius, slope, W)
        r[i], r_th[i], r_z[i], _, _ = _wall_nb(c, s, z[i], W)
        det[i] = pv


def wall_radius_jit(theta_rad: np.ndarray, z_m: np.ndarray, model: WallModel | Mapping[str, Any]
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The numba wall (what the ray caster sees) at map-frame points.

    Parameters
    ----------
    theta_rad, z_m : array_like
        Map-frame points (radians, metres), broadcastable.
    model : WallModel or mapping
        The wall or a truth mapping.

    Returns
    -------
    r_wall, dr_dtheta, dr_dz, deterioration : numpy.ndarray
        Wall radius (m), its derivatives (m/rad, unitless) and the signed patch depth (m).
    """
    arrays = pack_wall(model)
    theta, z = np.broadcast_arrays(np.asarray(theta_rad, np.float64), np.asarray(z_m, np.float64))
    shape = theta.shape
    th = np.ascontiguousarray(theta.reshape(-1))
    zz = np.ascontiguousarray(z.reshape(-1))
    outs = [np.empty(th.shape[0]) for _ in range(4)]
    _wall_many(th, zz, arrays.flat, *outs)
    return tuple(o.reshape(shape) for o in outs)  # type: ignore[return-value]
