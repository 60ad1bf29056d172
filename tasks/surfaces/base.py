"""The reference-surface interface that every method (nominal, strips, bspline, robust) implements.

A reference surface lives in the map frame (``furnace_wall.tasks.frame``): it gives the reference radius
R(theta, z) of the undeteriorated wall and its partial derivatives, from which the signed
difference of a measured point along the surface normal follows (positive = wearing, the point
lies farther from the axis than the reference).
"""

from __future__ import annotations

import abc
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

import numpy as np

from furnace_wall.tasks.profile import Segment


def flat_points(theta_rad: np.ndarray, z_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, tuple]:
    """Broadcast (theta, z) and flatten them to contiguous float64 for a kernel; also the shape
    to give the results back."""
    theta, z = np.broadcast_arrays(np.asarray(theta_rad, dtype=np.float64),
                                   np.asarray(z_m, dtype=np.float64))
    return (np.ascontiguousarray(theta).reshape(-1), np.ascontiguousarray(z).reshape(-1),
            theta.shape)


class ReferenceSurface(abc.ABC):
    """A fitted reference surface r = R(theta, z) in cylindrical coordinates about the axis."""

    #: the method's name, as in ``references/<method>`` and ``maps/<method>``
    method: ClassVar[str]

    @classmethod
    @abc.abstractmethod
    def fit(
        cls,
        theta_rad: np.ndarray,
        z_m: np.ndarray,
        r_m: np.ndarray,
        segments: Sequence[Segment],
        **params: Any,
    ) -> ReferenceSurface:
        """Fit to section points given in the map frame (1-D float64 arrays of equal length)."""

    @abc.abstractmethod
    def evaluate(
        self, theta_rad: np.ndarray, z_m: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """R (metres), dR/dtheta (metres per radian) and dR/dz (unitless) at the given points."""

    @abc.abstractmethod
    def to_params(self) -> dict[str, Any]:
        """The fitted parameters as JSON-compatible values (lists, floats, strings)."""

    @classmethod
    @abc.abstractmethod
    def from_params(cls, params: Mapping[str, Any]) -> ReferenceSurface:
        """Rebuild a surface from :meth:`to_params` output."""

    def difference(self, theta_rad: np.ndarray, z_m: np.ndarray, r_m: np.ndarray) -> np.ndarray:
        """Signed distance (metres) from the reference along its normal; positive = wearing.

        For r = R(theta, z) the unit normal in (r, theta, z) is proportional to
        (1, -R_theta / R, -R_z), so the distance of (theta, z, r) is, to first order,
        (r - R) / sqrt(1 + (R_theta / R)^2 + R_z^2).
        """
        radius, d_theta, d_z = self.evaluate(theta_rad, z_m)
        scale = np.sqrt(1.0 + (d_theta / radius) ** 2 + d_z**2)
        return (np.asarray(r_m, dtype=np.float64) - radius) / scale


class ReducibleFit(abc.ABC):
    """A fit made of passes over *all* section points, each pass a sum of per-chunk partials.

    It can run without ever gathering the points: for each pass a caller calls :meth:`partial`
    in one task per chunk of points (map frame), sums the partials in a tree with
    :meth:`combine`, and hands the total to :meth:`update`, which returns the next state and
    whether the fit is done; :meth:`finish` builds the surface. States and partials are small
    (control-point sized) and picklable. ``fit_in_memory`` runs the same sequence on arrays in
    one process and must give the same result up to rounding; the pipeline uses it on its
    bounded sample of section points (``furnace_wall.pipeline.stages.fit``).
    """

    @abc.abstractmethod
    def start(self) -> Any:
        """The state of the first pass."""

    @abc.abstractmethod
    def partial(self, state: Any, theta_rad: np.ndarray, z_m: np.ndarray,
                r_m: np.ndarray) -> Any:
        """This chunk's share of the pass (e.g. weighted normal equations); pure."""

    @abc.abstractmethod
    def combine(self, a: Any, b: Any) -> Any:
        """Sum of two partials (associative and commutative up to rounding)."""

    @abc.abstractmethod
    def update(self, state: Any, total: Any) -> tuple[Any, bool]:
        """Solve with the pass's total; (next state, done)."""

    @abc.abstractmethod
    def finish(self, state: Any) -> ReferenceSurface:
        """The fitted surface from the final state."""

    def fit_in_memory(self, theta_rad: np.ndarray, z_m: np.ndarray, r_m: np.ndarray,
                      *, chunk: int = 250_000, max_passes: int = 50) -> ReferenceSurface:
        state = self.start()
        for _ in range(max_passes):
            total = None
            for s in range(0, max(theta_rad.size, 1), chunk):
                part = self.partial(state, theta_rad[s:s + chunk], z_m[s:s + chunk],
                                    r_m[s:s + chunk])
                total = part if total is None else self.combine(total, part)
            state, done = self.update(state, total)
            if done:
                break
        return self.finish(state)
