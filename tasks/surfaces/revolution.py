"""Surfaces of revolution (cylinder, cone, torus) whose axis is parallel to the map axis, offset.

A segment surface has its own axis: the line parallel to the map's z axis through the point
(a, b) of the map's horizontal plane (metres, along e1 and e2 of ``furnace_wall.tasks.frame``). About that axis
it is a radius profile rho(z) of ``furnace_wall.tasks.profile.Segment`` semantics (cylinder, cone, torus with
the parameters ``Segment`` documents). The map, though, measures radii from its own axis, so the
reference radius along the ray at angle theta and height z is where that ray meets the surface:

    R(theta, z) = a cos(theta) + b sin(theta) + sqrt(rho(z)^2 - (a sin(theta) - b cos(theta))^2)

(the ray t (cos theta, sin theta), t > 0, meets the circle |x - (a, b)| = rho at the root above).
With P = a cos(theta) + b sin(theta), Q = a sin(theta) - b cos(theta), S = sqrt(rho^2 - Q^2):

    dR/dtheta = -Q R / S,        dR/dz = rho rho'(z) / S.

A piecewise surface (one offset revolution surface per segment, ``segment_index`` semantics: the
end segments extend below the first and above the last) is encoded as a float64 table with one
row per segment, bottom to top, columns ``TABLE_COLUMNS``:

    kind (0 cylinder, 1 cone, 2 torus), z_min, z_max, p0, p1, p2, p3, a_m, b_m

with p0..p3 = (radius, -, -, -), (radius_bottom, radius_top, -, -) or
(center_z, center_r, tube_radius, sign). ``evaluate_offset_profile`` evaluates such a table with
one fused numba kernel; ``offset_profile_difference`` gives the signed normal difference of
points to such a table in one pass (the raster's per-point cost); ``offset_revolution_radius``
is the same ray formula in plain numpy for callers that bring their own rho(z) (strip surfaces,
blended profiles).

Normal difference
-----------------
For r = R(theta, z) the first-order normal distance of (theta, z, r) is (r - R) / N with
N = sqrt(1 + (R_theta / R)^2 + R_z^2) (``base.ReferenceSurface.difference``). Here
R_theta / R = -Q / S and R_z = rho rho' / S, and S^2 + Q^2 = rho^2, so

    N = rho sqrt(1 + rho'^2) / S,      difference = (r - R) S / (rho sqrt(1 + rho'^2)).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from furnace_wall.tasks._jit import ngjit, ngjit_ieee, ngjit_inline
from furnace_wall.tasks.kinds import CONE, CYLINDER, KIND_CODES
from furnace_wall.tasks.kinds import KIND_PARAMS as _PARAM_ORDER
from furnace_wall.tasks.profile import Segment

TABLE_COLUMNS = ("kind", "z_min", "z_max", "p0", "p1", "p2", "p3", "a_m", "b_m")
#: same clamp of z - center_z as ``Segment.radius`` (keeps the torus slope finite at its poles)
_TORUS_CLAMP = 1.0 - 1e-9

# sin and cos of one angle for the per-point kernels: fdlibm's kernels on [-pi/4, pi/4] after a
# Cody-Waite reduction by pi/2 (absolute error <= 2.3e-16 for |theta| up to ~1e5, against
# libm's 1 ulp), without libm calls, so faster than np.sin plus np.cos in numba
_INV_PIO2 = 6.36619772367581382433e-01
_PIO2_1 = 1.57079632673412561417e00    # the first 33 bits of pi/2: k * _PIO2_1 is exact
_PIO2_1T = 6.07710050650619224932e-11  # pi/2 - _PIO2_1
_S1, _S2, _S3 = -1.66666666666666324348e-01, 8.33333333332248946124e-03, -1.98412698298579493134e-04
_S4, _S5, _S6 = 2.75573137070700676789e-06, -2.50507602534068634195e-08, 1.58969099521155010221e-10
_C1, _C2, _C3 = 4.16666666666666019037e-02, -1.38888888888741095749e-03, 2.48015872894767294178e-05
_C4, _C5, _C6 = -2.75573143513906633035e-07, 2.08757232129817482790e-09, -1.13596475577881948265e-11


@ngjit_inline
def sincos(theta):  # pragma: no cover - compiled
    """(sin theta, cos theta) of a finite angle in radians (numba; see above)."""
    kf = math.floor(theta * _INV_PIO2 + 0.5)
    x = (theta - kf * _PIO2_1) - kf * _PIO2_1T
    k = int(kf) & 3
    z = x * x
    sn = x + x * z * (_S1 + z * (_S2 + z * (_S3 + z * (_S4 + z * (_S5 + z * _S6)))))
    cs = 1.0 - 0.5 * z + z * z * (_C1 + z * (_C2 + z * (_C3 + z * (_C4 + z * (_C5 + z * _C6)))))
    s = sn if (k & 1) == 0 else cs
    c = cs if (k & 1) == 0 else sn
    if k == 1 or k == 2:
        c = -c
    if k >= 2:
        s = -s
    return s, c


def offset_revolution_radius(
    theta_rad: np.ndarray,
    a_m: float | np.ndarray,
    b_m: float | np.ndarray,
    rho_m: np.ndarray,
    drho_dz: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Radius from the map axis of a surface of revolution about an offset parallel axis.

    Parameters
    ----------
    theta_rad : array
        Ray angle in the map frame (radians).
    a_m, b_m : float or array
        The surface's own axis passes through (a, b) of the map's horizontal plane (metres).
    rho_m : array
        The surface's radius about its own axis at the rays' heights (metres).
    drho_dz : array
        d rho / dz at the rays' heights (unitless).

    Returns
    -------
    R, dR_dtheta, dR_dz : arrays
        Distance from the map axis along the ray to the surface (metres), its derivative in
        theta (metres per radian) and in z (unitless); NaN where the ray misses the surface
        (the map axis is outside it). All inputs broadcast.
    """
    theta = np.asarray(theta_rad, dtype=np.float64)
    a = np.asarray(a_m, dtype=np.float64)
    b = np.asarray(b_m, dtype=np.float64)
    rho = np.asarray(rho_m, dtype=np.float64)
    drho = np.asarray(drho_dz, dtype=np.float64)
    c = np.cos(theta)
    s = np.sin(theta)
    p = a * c + b * s
    q = a * s - b * c
    disc = rho * rho - q * q
    root = np.sqrt(np.where(disc > 0.0, disc, np.nan))
    radius = p + root
    return radius, -q * radius / root, rho * drho / root


def segment_table(
    segments: Sequence[Segment], offsets_m: Sequence[tuple[float, float]] | np.ndarray
) -> np.ndarray:
    """Encode segments (bottom to top) and their axis offsets as a ``TABLE_COLUMNS`` table.

    Parameters
    ----------
    segments : sequence of Segment
        The segments ordered by ``z_min``, parameters about their own axes.
    offsets_m : sequence of (a, b)
        Each segment's axis offset from the map axis (metres).

    Returns
    -------
    np.ndarray
        float64 array of shape (len(segments), 9).
    """
    offsets = np.asarray(offsets_m, dtype=np.float64).reshape(-1, 2)
    if len(segments) == 0:
        raise ValueError("no segments")
    if offsets.shape[0] != len(segments):
        raise ValueError(f"{offsets.shape[0]} offsets for {len(segments)} segments")
    table = np.zeros((len(segments), len(TABLE_COLUMNS)), dtype=np.float64)
    for k, seg in enumerate(segments):
        if k and seg.z_min < segments[k - 1].z_min:
            raise ValueError("segments are not ordered bottom to top")
        table[k, 0] = KIND_CODES[seg.type]
        table[k, 1] = seg.z_min
        table[k, 2] = seg.z_max
        for j, name in enumerate(_PARAM_ORDER[seg.type]):
            table[k, 3 + j] = float(seg.params[name])
        table[k, 7:9] = offsets[k]
    return table


def evaluate_offset_profile(
    theta_rad: np.ndarray, z_m: np.ndarray, table: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """R, dR/dtheta and dR/dz of a piecewise offset surface of revolution (``segment_table``).

    Parameters
    ----------
    theta_rad, z_m : arrays
        Ray angles (radians) and heights along the map axis (metres); they broadcast.
    table : np.ndarray
        A ``segment_table`` (one row per segment, bottom to top).

    Returns
    -------
    R, dR_dtheta, dR_dz : arrays of the broadcast shape
        Metres, metres per radian, unitless. NaN where an input is NaN or the ray misses.
    """
    table = _check_table(table)
    theta, z = np.broadcast_arrays(
        np.asarray(theta_rad, dtype=np.float64), np.asarray(z_m, dtype=np.float64)
    )
    shape = theta.shape
    theta_flat = np.ascontiguousarray(theta).reshape(-1)
    z_flat = np.ascontiguousarray(z).reshape(-1)
    radius = np.empty(theta_flat.size)
    d_theta = np.empty(theta_flat.size)
    d_z = np.empty(theta_flat.size)
    _evaluate_offset_profile(theta_flat, z_flat, table, radius, d_theta, d_z)
    return radius.reshape(shape), d_theta.reshape(shape), d_z.reshape(shape)


@ngjit_inline
def _segment_of(table, zi):  # pragma: no cover - compiled
    """The table row of height zi (``segment_index``: the end segments extend past the
    profile)."""
    last = table.shape[0] - 1
    k = 0
    while k < last and zi >= table[k, 2]:
        k += 1
    return k


@ngjit_inline
def _cone_slope(table, k):  # pragma: no cover - compiled
    return (table[k, 4] - table[k, 3]) / (table[k, 2] - table[k, 1])


@ngjit_inline
def _torus_rho(zi, zc, rc, tube, sign):  # pragma: no cover - compiled
    lim = tube * _TORUS_CLAMP
    dz = min(max(zi - zc, -lim), lim)
    root = np.sqrt(tube * tube - dz * dz)
    return rc + sign * root, -sign * dz / root


@ngjit_inline
def _segment_rho(table, k, zi):  # pragma: no cover - compiled
    """rho and d rho / dz of row k's profile about its own axis at height zi."""
    kind = table[k, 0]
    if kind == CYLINDER:
        return table[k, 3], 0.0
    if kind == CONE:
        drho = _cone_slope(table, k)
        return table[k, 3] + drho * (zi - table[k, 1]), drho
    return _torus_rho(zi, table[k, 3], table[k, 4], table[k, 5], table[k, 6])


@ngjit
def _evaluate_offset_profile(theta, z, table, radius, d_theta, d_z):  # pragma: no cover
    for i in range(theta.size):
        zi = z[i]
        th = theta[i]
        if not (np.isfinite(zi) and np.isfinite(th)):
            radius[i] = np.nan
            d_theta[i] = np.nan
            d_z[i] = np.nan
            continue
        k = _segment_of(table, zi)
        rho, drho = _segment_rho(table, k, zi)
        a = table[k, 7]
        b = table[k, 8]
        s, c = sincos(th)
        p = a * c + b * s
        q = a * s - b * c
        disc = rho * rho - q * q
        if disc <= 0.0:
            radius[i] = np.nan
            d_theta[i] = np.nan
            d_z[i] = np.nan
            continue
        sq = np.sqrt(disc)
        r = p + sq
        radius[i] = r
        d_theta[i] = -q * r / sq
        d_z[i] = rho * drho / sq


def offset_profile_difference(
    theta_rad: np.ndarray, z_m: np.ndarray, r_m: np.ndarray, table: np.ndarray
) -> np.ndarray:
    """Signed normal difference (metres, positive = wearing) of points to a ``segment_table``.

    Parameters
    ----------
    theta_rad, z_m, r_m : arrays
        Points in the map frame (radians, metres, metres); they broadcast.
    table : np.ndarray
        A ``segment_table`` (one row per segment, bottom to top).

    Returns
    -------
    np.ndarray
        (r - R) / sqrt(1 + (R_theta / R)^2 + R_z^2) (module docstring), of the broadcast shape;
        NaN where an input is NaN or the ray misses.
    """
    table = _check_table(table)
    theta, z, r = np.broadcast_arrays(
        np.asarray(theta_rad, dtype=np.float64),
        np.asarray(z_m, dtype=np.float64),
        np.asarray(r_m, dtype=np.float64),
    )
    shape = theta.shape
    out = np.empty(theta.size)
    _offset_profile_difference(
        np.ascontiguousarray(theta).reshape(-1), np.ascontiguousarray(z).reshape(-1),
        np.ascontiguousarray(r).reshape(-1), table, out,
    )
    return out.reshape(shape)


def _check_table(table: np.ndarray) -> np.ndarray:
    table = np.ascontiguousarray(table, dtype=np.float64)
    if table.ndim != 2 or table.shape[1] != len(TABLE_COLUMNS) or table.shape[0] == 0:
        raise ValueError(f"segment table has shape {table.shape}, expected (n>0, 9)")
    return table


# The difference kernel walks the points in *runs*: consecutive points of one segment with finite
# theta and z (a scan column climbs the wall, so its points stay in a segment for hundreds of
# rows). Each run goes, as slices, to a loop for its segment's kind with the segment's parameters
# held in registers and no branch, which LLVM vectorises (IEEE division, ``ngjit_ieee``; a loop
# over whole slices, as a loop from i0 to i1 with a possibly negative index that wraps round
# has no affine addresses); one loop that looks up every point's segment and kind is several
# times slower (the raster stage's time: ``benchmarks/bench_run.py``). The arithmetic per point
# is the same, so the results are the same bits.


@ngjit_inline
def _ray_difference(th, ri, rho, drho, a, b):  # pragma: no cover - compiled
    """The normal difference of one point (theta, r) to the surface of radius rho(z) and
    slope drho there, about the axis through (a, b); NaN where the ray misses."""
    s, c = sincos(th)
    q = a * s - b * c
    disc = rho * rho - q * q
    sq = np.sqrt(disc)
    d = (ri - (a * c + b * s + sq)) * sq / (rho * np.sqrt(1.0 + drho * drho))
    return d if disc > 0.0 else np.nan


@ngjit_ieee
def _run_cylinder(theta, r, out, rho, a, b):  # pragma: no cover - compiled
    for i in range(theta.size):
        out[i] = _ray_difference(theta[i], r[i], rho, 0.0, a, b)


@ngjit_ieee
def _run_cone(theta, z, r, out, z0, rho0, drho, a, b):  # pragma: no cover - compiled
    for i in range(theta.size):
        out[i] = _ray_difference(theta[i], r[i], rho0 + drho * (z[i] - z0), drho, a, b)


@ngjit_ieee
def _run_torus(theta, z, r, out, zc, rc, tube, sign, a, b):  # pragma: no cover - compiled
    for i in range(theta.size):
        rho, drho = _torus_rho(z[i], zc, rc, tube, sign)
        out[i] = _ray_difference(theta[i], r[i], rho, drho, a, b)


#: runs shorter than this are done point by point (a slice and a call cost more)
_MIN_RUN = 16


@ngjit
def _offset_profile_difference(theta, z, r, table, out):  # pragma: no cover - compiled
    last = table.shape[0] - 1
    n = theta.size
    i = 0
    while i < n:
        zi = z[i]
        if not (np.isfinite(zi) and np.isfinite(theta[i])):
            out[i] = np.nan
            i += 1
            continue
        k = _segment_of(table, zi)
        # segment k holds z in [lo, hi): the end segments extend past the profile
        lo = table[k - 1, 2] if k > 0 else -np.inf
        hi = table[k, 2] if k < last else np.inf
        j = i + 1
        while j < n and z[j] >= lo and z[j] < hi and np.isfinite(theta[j]):
            j += 1
        if j - i < _MIN_RUN:
            for m in range(i, j):
                rho, drho = _segment_rho(table, k, z[m])
                out[m] = _ray_difference(theta[m], r[m], rho, drho, table[k, 7], table[k, 8])
        else:
            kind = table[k, 0]
            a = table[k, 7]
            b = table[k, 8]
            if kind == CYLINDER:
                _run_cylinder(theta[i:j], r[i:j], out[i:j], table[k, 3], a, b)
            elif kind == CONE:
                drho = _cone_slope(table, k)
                _run_cone(theta[i:j], z[i:j], r[i:j], out[i:j], table[k, 1], table[k, 3], drho,
                          a, b)
            else:
                _run_torus(theta[i:j], z[i:j], r[i:j], out[i:j], table[k, 3], table[k, 4],
                           table[k, 5], table[k, 6], a, b)
        i = j
