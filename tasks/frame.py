"""The map frame: world points to (theta, z, r) about the furnace axis (docs/design.md, contracts).

For a world point q, with v = q - point:  z = v . direction + point_z / direction_z;
theta = atan2(v . e2, v . e1) wrapped to [0, 2 pi) (``turn_angle``), where e1 is world +x made
perpendicular to the axis and normalised and e2 = direction x e1; r is the distance of q from
the axis line.

z is the distance along the axis from the point where the axis crosses world height 0: it is
the world height for a vertical axis, does not depend on which point of the line is stored, and
stays near the world height for a tilted axis. (the first design wrote z = q . direction; with
survey coordinates, x ~ 500 000 m, that moves by ~50 m for a 0.01 degree change of the fitted
direction, so fitted and true frames could not be compared; this project uses the form above.)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from furnace_wall.tasks._jit import ngjit, ngjit_ieee, ngjit_inline

TWO_PI = 2.0 * np.pi


@dataclass(frozen=True, slots=True)
class AxisFrame:
    """The furnace axis: a point and a unit direction pointing up, world metres."""

    point: tuple[float, float, float]
    direction: tuple[float, float, float]

    @classmethod
    def from_arrays(cls, point: np.ndarray, direction: np.ndarray) -> AxisFrame:
        d = np.asarray(direction, dtype=np.float64)
        n = float(np.linalg.norm(d))
        if not np.isfinite(n) or n == 0.0:
            raise ValueError(f"axis direction {direction!r} is not a non-zero vector")
        d = d / n
        if d[2] < 0:
            d = -d
        if d[2] <= 0:
            raise ValueError(f"axis direction {direction!r} is horizontal; it must point up")
        p = np.asarray(point, dtype=np.float64)
        return cls(tuple(float(v) for v in p), tuple(float(v) for v in d))  # type: ignore[arg-type]

    @classmethod
    def vertical(cls, x: float = 0.0, y: float = 0.0) -> AxisFrame:
        return cls((float(x), float(y), 0.0), (0.0, 0.0, 1.0))

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(e1, e2, direction) as float64 unit vectors."""
        d = np.asarray(self.direction, dtype=np.float64)
        x = np.array([1.0, 0.0, 0.0])
        e1 = x - np.dot(x, d) * d
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(d, e1)
        return e1, e2, d

    def to_dict(self) -> dict[str, list[float]]:
        return {"point": list(self.point), "direction": list(self.direction)}

    @classmethod
    def from_dict(cls, d: dict) -> AxisFrame:
        return cls.from_arrays(np.asarray(d["point"]), np.asarray(d["direction"]))

    def to_cylindrical(self, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World points (..., 3) to (theta_rad, z_m, r_m) arrays of shape (...); NaN stays NaN."""
        xyz = np.asarray(xyz, dtype=np.float64)
        shape = xyz.shape[:-1]
        theta, z, r = self.rows_to_cylindrical(xyz.reshape(-1, 3), np.zeros(3), finite_only=False)
        return theta.reshape(shape), z.reshape(shape), r.reshape(shape)

    def rows_to_cylindrical(self, flat: np.ndarray, origin: np.ndarray, *,
                            finite_only: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(theta_rad, z_m, r_m) of the (n, 3) points ``origin + float64(flat)`` (float32 or
        float64 rows); with ``finite_only``, of the rows whose x is finite only, in order."""
        flat = np.ascontiguousarray(flat)
        e1, e2, d = self.basis()
        p = np.asarray(self.point, dtype=np.float64)
        theta = np.empty(flat.shape[0])
        z = np.empty(flat.shape[0])
        r = np.empty(flat.shape[0])
        n = int(axis_components(flat, origin, p, e1, e2, d, theta, z, r, finite_only))
        polar_in_place(theta, r, n)
        return theta[:n], z[:n], r[:n]

    def to_world(self, theta: np.ndarray, z: np.ndarray, r: np.ndarray) -> np.ndarray:
        """(theta_rad, z_m, r_m) back to world points (..., 3)."""
        e1, e2, d = self.basis()
        p = np.asarray(self.point, dtype=np.float64)
        theta, z, r = np.broadcast_arrays(np.asarray(theta, float), np.asarray(z, float),
                                          np.asarray(r, float))
        # the foot on the axis: foot = p + (z - p_z / d_z) d
        foot = p + (z[..., None] - p[2] / d[2]) * d
        radial = np.cos(theta)[..., None] * e1 + np.sin(theta)[..., None] * e2
        return foot + r[..., None] * radial


# atan(x) = x + x s (-1/3 + s/5 - s^2/7 + ...), s = x^2, for |x| <= tan(pi/8): the series to
# s^19 / 39 (the next term is below 4e-17 there), in Horner form written out (a loop over a
# tuple of coefficients keeps numba from vectorising the caller)
_TAN_PI_8 = 0.41421356237309503
_PI_4 = 0.25 * np.pi
_PI_2 = 0.5 * np.pi


@ngjit_inline
def _atan_octant(x):  # pragma: no cover - compiled
    s = x * x
    p = ((((((((-1.0 / 39 * s + 1.0 / 37) * s - 1.0 / 35) * s + 1.0 / 33) * s - 1.0 / 31) * s
              + 1.0 / 29) * s - 1.0 / 27) * s + 1.0 / 25) * s - 1.0 / 23)
    p = ((((((((((p * s + 1.0 / 21) * s - 1.0 / 19) * s + 1.0 / 17) * s - 1.0 / 15) * s
                + 1.0 / 13) * s - 1.0 / 11) * s + 1.0 / 9) * s - 1.0 / 7) * s + 1.0 / 5) * s
         - 1.0 / 3)
    return x + x * s * p


@ngjit_inline
def turn_angle(b, a):  # pragma: no cover - compiled
    """atan2(b, a) wrapped to [0, 2 pi), without branches so that a loop of it vectorises
    (libm's atan2 is a call per point, several times slower here: the raster tasks in
    ``benchmarks/bench_profile.py``); within 1e-15 rad of libm's.
    atan2(+-0, +-0) = 0 (libm's is pi for a = -0); a non-finite input gives NaN."""
    ax = abs(a)
    ay = abs(b)
    mx = max(ax, ay)
    mn = min(ax, ay)
    # the first octant's angle mn / mx, reduced to |x| <= tan(pi / 8)
    big = mn > _TAN_PI_8 * mx
    num = mn - mx if big else mn
    den = mn + mx if big else mx
    den = den if mx > 0.0 else 1.0
    t = _atan_octant(num / den) + (_PI_4 if big else 0.0)
    t = _PI_2 - t if ay > ax else t
    t = np.pi - t if a < 0.0 else t
    t = TWO_PI - t if b < 0.0 else t
    t = t - TWO_PI if t >= TWO_PI else t
    return t + 0.0 * (a + b)  # NaN (and inf - inf) propagate


@ngjit_ieee
def polar_in_place(a, b, n):  # pragma: no cover - compiled
    """The first ``n`` (a, b) to (theta, r): a[i] = turn_angle(b[i], a[i]), b[i] = hypot."""
    for i in range(n):
        x = a[i]
        y = b[i]
        a[i] = turn_angle(y, x)
        b[i] = np.sqrt(x * x + y * y)


@ngjit
def axis_components(xyz, o, p, e1, e2, d, a, z, b, finite_only):  # pragma: no cover - compiled
    """The components about the axis of the points o + float64(xyz[i]) (float32 offsets from an
    origin o, or float64 world points with o = 0: x + 0.0 is x, and -0.0 + 0.0 = 0.0 gives the
    same v): a = v . e1, b = v . e2 and z, from row 0 on; with ``finite_only``, only of the rows
    whose x is finite, packed. Returns how many rows were written. theta and r follow in
    :func:`polar_in_place`, a loop of its own that vectorises."""
    z0 = p[2] / d[2]
    n = 0
    for i in range(xyz.shape[0]):
        x = np.float64(xyz[i, 0]) + o[0]
        if finite_only and not np.isfinite(x):
            continue
        vx = x - p[0]
        vy = (np.float64(xyz[i, 1]) + o[1]) - p[1]
        vz = (np.float64(xyz[i, 2]) + o[2]) - p[2]
        a[n] = vx * e1[0] + vy * e1[1] + vz * e1[2]
        b[n] = vx * e2[0] + vy * e2[1] + vz * e2[2]
        z[n] = vx * d[0] + vy * d[1] + vz * d[2] + z0
        n += 1
    return n
