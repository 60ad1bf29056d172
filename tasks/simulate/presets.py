"""Simulator presets (``paper-*`` and ``furnace``) and the scan generator.

- ``paper-none``, ``paper-small``, ``paper-large`` (the paper's section 4): one cylinder 10 m
  high and 10 m round (R = 10 / (2 pi)) about a vertical axis through the origin, the distortion
  ``A sin(2 pi z / 6.6) sin(2 theta)`` with A = 0 / 0.10 / 0.50 m. The paper's circumferential
  wavelength of 6.6 m would give 10 / 6.6 = 1.52 waves, which does not close at theta = 0, so
  it is rounded to n = 2 whole waves (a 5 m wavelength along the circumference); truth.json says
  so. 9 wearing patches (z = 7 m) and 9 scaffolding patches (z = 3 m), 0.3 m x 0.3 m, 1 to 9 cm
  deep growing with theta, centred at arc lengths 1, 2, ..., 9 m (clear of theta = 0). The
  paper gives no patch size ("arbitrary width"); the size decides whether its 8 x 8 B-spline
  (1.25 m spans) can tell a patch from the distortion, as the paper reports it can: measured on
  ``paper-none``, the B-spline absorbs enough of 0.6 m patches to leave 6 % of the healthy wall
  past 1 cm around them, 0.8 % at 0.4 m and 0.2 % at 0.3 m (``benchmarks/table3.py``). One scan
  of 500 x 500 points sampled on the regular (theta, z) grid of cell centres (columns = theta,
  rows = z) in world coordinates (identity matrix), Gaussian noise sigma 3 mm on each coordinate
  (as the paper: "normal distribution errors were added to coordinates").
- ``furnace``: a scanner model of a furnace 23 m high and 40 m round (at ``scale = 1``) with the
  profile of the paper's Table 1 (cylinder 7.20 m of radius 5.8 m, cone 1.10 m widening to
  6.4 m, cylinder 13.75 m, torus fillet 0.85 m curving in with a tube of 1.0 m), a tilted
  (0.2-0.5 degrees) and offset true axis, a smooth as-built distortion (a few low-order sines),
  14 patches of both signs, 3 pipes, a platform ring at mid height, a floor and 12 scanners
  (9 near the bottom, 3 on the platform) each in its own yawed and slightly tilted frame.
  Each scan is an equal-angle grid, columns = azimuth over 360 degrees, rows = zenith from 12
  to 150 degrees (0 = up), with the same angular step both ways (so columns ~ 2.6 x rows) and
  ``points / 12`` rays; points thin out high up as in a real furnace. Range noise 2.5 mm
  (Gaussian along the ray); intensity = albedo (0.3 + 0.7 cos incidence) 80 / (80 + range)
  plus 0.015 noise; missing returns (NaN, intensity 0.5): 1.5 % random dropout, rays leaving
  through the top opening, ranges beyond 60 m and incidence beyond acos(0.02). Floor, pipe and
  platform points are real returns (``SimScan.hit`` says what each ray hit).

``scale`` multiplies every furnace length (profile, positions, pipes, distortion wavelengths);
the deterioration (patch sizes and depths, distortion amplitudes) is multiplied by
``min(scale, 1)`` so a small furnace is a miniature, and a large one keeps real-sized patches
and gets more of them (14 * scale^2). The default point count is 4 M * scale^2.

Heights: every z (segments, patches, distortion origin, scanner heights in truth.json) is a
map-frame height of :mod:`furnace_wall.tasks.frame` about the true axis, taken from ``AxisFrame`` itself
(the height of the axis point plus the distance along the axis), so it follows that module's
convention (today: the distance along the axis from where it crosses world height 0).

Random numbers: the layout (patches, distortion, axis, scanners) comes from
``default_rng(SeedSequence(seed, spawn_key=(0,)))``, scan i's noise from ``spawn_key=(1, i)``,
so a scan does not depend on the others and the truth does not depend on ``points``.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from furnace_wall.tasks.frame import AxisFrame
from furnace_wall.tasks.kinds import SegmentKind
from furnace_wall.tasks.profile import Segment, profile_radius
from furnace_wall.tasks.simulate.raycast import WALL, ScannerModel, Scene, cast_scan
from furnace_wall.tasks.simulate.wall import (
    Distortion,
    DistortionTerm,
    Patch,
    WallModel,
    pack_wall,
    wall_radius,
)

PRESETS: tuple[str, ...] = ("paper-none", "paper-small", "paper-large", "furnace")

PAPER_AMPLITUDE_M = {"paper-none": 0.0, "paper-small": 0.10, "paper-large": 0.50}
PAPER_HEIGHT_M = 10.0
PAPER_CIRCUMFERENCE_M = 10.0
PAPER_WAVELENGTH_M = 6.6
PAPER_SIDE = 500
PAPER_SIGMA_M = 0.003
#: side of the paper presets' square patches (the paper: "arbitrary width"), see the module doc
PAPER_PATCH_M = 0.3

FURNACE_SCANS = 12
FURNACE_POINTS = 4_000_000
ZENITH_MIN_DEG = 12.0
ZENITH_MAX_DEG = 150.0
SCALE_RANGE = (0.1, 10.0)


@dataclass(frozen=True, slots=True)
class SimScan:
    """One simulated scan in its own scanner frame.

    ``xyz`` (columns, rows, 3) float64 scanner-frame metres, NaN for missing returns;
    ``intensity`` (columns, rows) float32 in [0, 1] (0.5 where missing); ``matrix`` (4, 4) the
    registration, world = [x y z 1] . matrix (rows 0-2 the scanner axes in world, row 3 the
    position); ``hit`` (columns, rows) uint8, what each ray hit (0 missing, 1 wall, 2 floor,
    3 pipe, 4 platform: ``furnace_wall.tasks.simulate.raycast.HIT_NAMES``).
    """

    xyz: np.ndarray
    intensity: np.ndarray
    matrix: np.ndarray
    scanner_position: tuple[float, float, float]
    scanner_axes: np.ndarray
    hit: np.ndarray


@dataclass(frozen=True, slots=True)
class Simulation:
    """A simulated campaign: the truth and a generator of its scans (one in memory at a time)."""

    preset: str
    seed: int
    truth: dict
    n_scans: int
    _plan: Any = field(repr=False, compare=False)

    def scans(self) -> Iterator[SimScan]:
        """Generate the scans in order; the same (preset, seed, scale, points) gives identical
        arrays."""
        for i in range(self.n_scans):
            yield self._plan.scan(i)

    def scan(self, index: int) -> SimScan:
        """Generate scan ``index`` alone (it does not depend on the others)."""
        if not 0 <= index < self.n_scans:
            raise IndexError(f"scan index {index} is not in [0, {self.n_scans})")
        return self._plan.scan(index)


def simulate(preset: str, *, seed: int = 0, scale: float = 1.0,
             points: int | None = None) -> Simulation:
    """Set up a simulated campaign.

    Parameters
    ----------
    preset : str
        One of :data:`PRESETS`.
    seed : int
        Non-negative seed of every random draw.
    scale : float
        Furnace size factor (``furnace`` only; the paper presets need 1).
    points : int, optional
        Approximate total point count over all scans; default 500 x 500 for the paper presets
        and 4 M * scale^2 for ``furnace``. The paper grid stays square.

    Returns
    -------
    Simulation
        Truth and scan generator.

    Raises
    ------
    ValueError
        On an unknown preset or an out-of-range seed, scale or point count.
    """
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"seed {seed!r} is not a non-negative integer")
    seed = int(seed)
    scale = float(scale)
    if preset.startswith("paper"):
        if scale != 1.0:
            raise ValueError(f"the paper presets have a fixed 10 m x 10 m wall; scale must be 1, "
                             f"got {scale!r}")
        side = PAPER_SIDE if points is None else int(round(np.sqrt(_check_points(points, 64))))
        plan: Any = _PaperPlan.build(preset, seed, side)
    else:
        if not SCALE_RANGE[0] <= scale <= SCALE_RANGE[1]:
            raise ValueError(f"scale {scale!r} is not in [{SCALE_RANGE[0]}, {SCALE_RANGE[1]}]")
        total = (int(round(FURNACE_POINTS * scale**2)) if points is None
                 else _check_points(points, FURNACE_SCANS * 64))
        plan = _FurnacePlan.build(seed, scale, total)
    return Simulation(preset, seed, plan.truth, plan.n_scans, plan)


def _check_points(points: int, minimum: int) -> int:
    if isinstance(points, bool) or not isinstance(points, int | np.integer) or points < minimum:
        raise ValueError(f"points {points!r} is not an integer >= {minimum}")
    return int(points)


def _scan_rng(seed: int, index: int, key: tuple[int, ...] = (1,)) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(*key, index)))


def _layout_rng(seed: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(0,)))


def _wrap_pi(a: float) -> float:
    return float((a + np.pi) % (2.0 * np.pi) - np.pi)


# ---------------------------------------------------------------------------------------------
# paper presets


def paper_model(preset: str) -> WallModel:
    """The paper preset's wall: cylinder, sine distortion and the 18 patches."""
    radius = PAPER_CIRCUMFERENCE_M / (2.0 * np.pi)
    seg = Segment(SegmentKind.CYLINDER, 0.0, PAPER_HEIGHT_M, {"radius": radius})
    amp = PAPER_AMPLITUDE_M[preset]
    waves = int(round(PAPER_CIRCUMFERENCE_M / PAPER_WAVELENGTH_M))
    terms = (DistortionTerm(amp, waves, 0.0, PAPER_WAVELENGTH_M, 0.0),) if amp > 0 else ()
    desc = (f"A sin(2 pi z / {PAPER_WAVELENGTH_M}) sin({waves} theta), A = {amp} m: the paper's "
            f"wavelength {PAPER_WAVELENGTH_M} m along the height; along the {PAPER_CIRCUMFERENCE_M}"
            f" m circumference {PAPER_CIRCUMFERENCE_M}/{PAPER_WAVELENGTH_M} = "
            f"{PAPER_CIRCUMFERENCE_M / PAPER_WAVELENGTH_M:.2f} waves rounded to {waves} so the "
            f"wall closes at theta = 0")
    patches = []
    for band, (sign, z_c) in enumerate(((1, 7.0), (-1, 3.0))):
        for k in range(9):
            s_c = 1.0 + k                         # arc length of the centre, metres
            patches.append(Patch(band * 9 + k, sign, s_c / radius, z_c, PAPER_PATCH_M,
                                 PAPER_PATCH_M, 0.01 * (k + 1)))
    return WallModel((seg,), Distortion(terms, 0.0, desc), tuple(patches))


@dataclass(frozen=True, slots=True)
class _PaperPlan:
    model: WallModel
    seed: int
    side: int
    truth: dict
    n_scans: int = 1

    @classmethod
    def build(cls, preset: str, seed: int, side: int) -> _PaperPlan:
        model = paper_model(preset)
        frame = AxisFrame.vertical()
        truth: dict[str, Any] = {"preset": preset, "seed": seed, "scale": 1.0,
                                 "axis": frame.to_dict()}
        truth.update(model.truth_parts())
        truth["noise_sigma_m"] = PAPER_SIGMA_M
        truth["noise"] = "Gaussian on each world coordinate"
        truth["scanners"] = [{"position": [0.0, 0.0, 0.0], "yaw_rad": 0.0}]
        truth["grid"] = {
            "kind": "theta-z", "columns": side, "rows": side,
            "theta_start_rad": np.pi / side, "theta_step_rad": 2.0 * np.pi / side,
            "z_start_m": 0.5 * PAPER_HEIGHT_M / side, "z_step_m": PAPER_HEIGHT_M / side,
            "description": "column j at theta = (j + 0.5) 2 pi / columns, row i at "
                           "z = (i + 0.5) height / rows",
        }
        truth["points"] = side * side
        return cls(model, seed, side, truth)

    def scan(self, index: int) -> SimScan:
        n = self.side
        theta = (np.arange(n) + 0.5) * (2.0 * np.pi / n)
        z = (np.arange(n) + 0.5) * (PAPER_HEIGHT_M / n)
        th, zz = np.meshgrid(theta, z, indexing="ij")          # (columns, rows)
        r = wall_radius(th, zz, self.model)
        rng = _scan_rng(self.seed, index)
        xyz = np.stack([r * np.cos(th), r * np.sin(th), zz], axis=-1)
        xyz += PAPER_SIGMA_M * rng.standard_normal(xyz.shape)
        intensity = np.clip(0.8 + 0.02 * rng.standard_normal(th.shape), 0.0, 1.0)
        return SimScan(xyz, intensity.astype(np.float32), np.eye(4), (0.0, 0.0, 0.0), np.eye(3),
                       np.full(th.shape, WALL, dtype=np.uint8))


# ---------------------------------------------------------------------------------------------
# furnace preset


def _rotation_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _small_tilt(tx: float, ty: float) -> np.ndarray:
    """Rotation by tx about x then ty about y (radians)."""
    cx, sx, cy, sy = np.cos(tx), np.sin(tx), np.cos(ty), np.sin(ty)
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]])
    ry = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
    return ry @ rx


def furnace_segments(scale: float, z_bottom: float) -> tuple[Segment, ...]:
    """The paper's Table 1 profile, bottom at frame height ``z_bottom`` (metres)."""
    s = scale
    r1, r3, tube = 5.8 * s, 6.4 * s, 1.0 * s
    z = z_bottom + np.cumsum([0.0, 7.20 * s, 1.10 * s, 13.75 * s, 0.85 * s])
    return (
        Segment(SegmentKind.CYLINDER, z[0], z[1], {"radius": r1}),
        Segment(SegmentKind.CONE, z[1], z[2], {"radius_bottom": r1, "radius_top": r3}),
        Segment(SegmentKind.CYLINDER, z[2], z[3], {"radius": r3}),
        Segment(SegmentKind.TORUS, z[3], z[4], {"center_z": z[3], "center_r": r3 - tube,
                                      "tube_radius": tube, "sign": 1.0}),
    )


def _furnace_patches(rng: np.random.Generator, segments: tuple[Segment, ...], scale: float
                     ) -> tuple[Patch, ...]:
    d = min(scale, 1.0)
    z0, z1 = segments[0].z_min, segments[-1].z_min      # patches stay below the torus fillet
    margin = 0.4 * scale
    n = int(round(14 * max(scale, 1.0) ** 2))
    signs = np.array([1, -1] * ((n + 1) // 2))[:n]
    rng.shuffle(signs)
    strata = rng.permutation(n)
    span = (z1 - z0) - 2.0 * margin
    gap = 0.3 * d
    placed: list[tuple[Patch, float]] = []             # with the angular half-width
    for k in range(n):
        for _attempt in range(400):
            depth = rng.uniform(0.02, 0.15) * d
            lo = max(0.3 * d, 8.0 * depth)
            width = rng.uniform(lo, 1.5 * d)
            height = rng.uniform(lo, 1.5 * d)
            zc = z0 + margin + (strata[k] + rng.uniform()) * span / n
            zc = min(max(zc, z0 + margin + 0.5 * height), z1 - margin - 0.5 * height)
            theta = rng.uniform(0.0, 2.0 * np.pi)
            zz = np.linspace(zc - 0.5 * height, zc + 0.5 * height, 65)
            r_min = float(np.min(profile_radius(segments, zz)[0]))
            half_th = (0.5 * width + 0.5 * gap) / r_min
            ok = all(
                abs(zc - q.z_m) >= 0.5 * (height + q.height_m) + gap
                or abs(_wrap_pi(theta - q.theta_rad)) >= half_th + q_half
                for q, q_half in placed
            )
            if ok:
                placed.append((Patch(k, int(signs[k]), theta, zc, width, height, depth),
                               half_th))
                break
        else:  # pragma: no cover - the wall has room for many more patches than 14 scale^2
            raise RuntimeError("could not place the deterioration patches without overlap")
    return tuple(p for p, _ in placed)


def _furnace_distortion(rng: np.random.Generator, scale: float, z_bottom: float) -> Distortion:
    d = min(scale, 1.0)
    waves = rng.choice(np.arange(2, 7), size=4, replace=False)
    terms = tuple(
        DistortionTerm(float(rng.uniform(0.015, 0.03) * d), int(n),
                       float(rng.uniform(0, 2 * np.pi)), float(rng.uniform(6.0, 16.0) * scale),
                       float(rng.uniform(0, 2 * np.pi)))
        for n in waves
    )
    desc = ("as-built distortion: a sum of 4 terms A sin(n theta + phi) sin(2 pi (z - z_origin_m)"
            " / L + psi) with whole wave numbers n in 2..6 (n = 0 would change the profile and "
            "n = 1 would bend the axis), A 1.5-3 cm, L 6-16 m (times scale)")
    return Distortion(terms, z_bottom, desc)


@dataclass(frozen=True, slots=True)
class _Scanner:
    position_world: np.ndarray      # (3,)
    axes_world: np.ndarray          # (3, 3) rows = scanner x, y, z
    position_local: np.ndarray      # (3,) x, y about the axis (e1, e2), frame z
    yaw_rad: float
    tilt_rad: tuple[float, float]


def _furnace_axis(rng: np.random.Generator) -> tuple[AxisFrame, np.ndarray, float]:
    """The true axis through the centre of the furnace bottom (survey-like offset, tilted by
    0.2-0.5 degrees), the bottom centre and its tilt in radians."""
    bottom = np.array([500012.0 + rng.uniform(-1, 1), 200004.0 + rng.uniform(-1, 1),
                       100.0 + rng.uniform(-0.5, 0.5)])
    tilt = float(np.radians(rng.uniform(0.2, 0.5)))
    azim = rng.uniform(0.0, 2.0 * np.pi)
    direction = np.array([np.sin(tilt) * np.cos(azim), np.sin(tilt) * np.sin(azim),
                          np.cos(tilt)])
    return AxisFrame.from_arrays(bottom, direction), bottom, tilt


def _furnace_occluders(rng: np.random.Generator, scale: float, z_bottom: float
                       ) -> tuple[np.ndarray, np.ndarray]:
    """3 pipes (x, y about the axis, radius, frame z of the top) standing 0.6 m in front of
    the lower wall, and a platform ring (frame z, inner and outer radius) at mid height."""
    s = scale
    az = (np.radians(rng.uniform(0, 360)) + 2 * np.pi / 3 * np.arange(3)
          + np.radians(rng.uniform(-20, 20, 3)))
    rho = (5.8 - 0.6) * s
    pipes = np.column_stack([rho * np.cos(az), rho * np.sin(az), np.full(3, 0.15 * s),
                             np.full(3, z_bottom + 18.0 * s)])
    platform = np.array([z_bottom + 10.5 * s, (6.4 - 1.7) * s, (6.4 - 0.3) * s])
    return pipes, platform


def _furnace_scanners(rng: np.random.Generator, scale: float, frame: AxisFrame,
                      bottom: np.ndarray, z_bottom: float, pipes: np.ndarray,
                      platform: np.ndarray, wall_in_m: float,
                      segments: tuple[Segment, ...]) -> tuple[_Scanner, ...]:
    """9 scanners 1.5 m above the floor at 0.3-0.6 R from the axis and 3 on the platform,
    clear of the pipes, each yawed at random and tilted by ~0.02 degrees."""
    s = scale
    e1, e2, ax = frame.basis()
    tripod = 1.5 * min(s, 1.0)
    out = []
    for k in range(FURNACE_SCANS):
        for _ in range(1000):
            if k < 9:
                phi = 2 * np.pi * k / 9 + rng.uniform(-0.25, 0.25)
                rho = rng.uniform(0.3, 0.6) * 5.8 * s
                zl = z_bottom + tripod
            else:
                phi = 2 * np.pi * (k - 9) / 3 + rng.uniform(-0.5, 0.5)
                rho = 0.5 * (platform[1] + platform[2])
                zl = platform[0] + tripod
            x, y = rho * np.cos(phi), rho * np.sin(phi)
            if np.min(np.hypot(pipes[:, 0] - x, pipes[:, 1] - y)) > 0.5 * s + pipes[0, 2]:
                break
        radius, _ = profile_radius(segments, np.array([zl]))
        if np.hypot(x, y) >= radius[0] - wall_in_m - 0.05 * s:  # pragma: no cover - layout
            raise RuntimeError("a scanner stands outside the wall")
        yaw = float(rng.uniform(0, 2 * np.pi))
        tx, ty = (float(v) for v in np.radians(rng.normal(0.0, 0.02, 2)))
        rot = _small_tilt(tx, ty) @ _rotation_z(yaw)        # columns: scanner axes in world
        # frame z is affine along the axis with unit rate, so this point has frame height zl
        pos_world = bottom + x * e1 + y * e2 + (zl - z_bottom) * ax
        out.append(_Scanner(pos_world, rot.T.copy(), np.array([x, y, zl]), yaw, (tx, ty)))
    return tuple(out)


def _furnace_grid(total_points: int) -> tuple[np.ndarray, np.ndarray]:
    """Equal-angle grid of one scan: azimuth over 360 degrees (columns), zenith from near up
    to looking down (rows), total_points / 12 points."""
    per_scan = total_points / FURNACE_SCANS
    ze0, ze1 = np.radians(ZENITH_MIN_DEG), np.radians(ZENITH_MAX_DEG)
    step = np.sqrt((ze1 - ze0) * 2 * np.pi / per_scan)
    rows = max(8, int(round((ze1 - ze0) / step)) + 1)
    cols = max(16, int(round(2 * np.pi / step)))
    return np.arange(cols) * (2 * np.pi / cols), np.linspace(ze0, ze1, rows)


@dataclass(frozen=True, slots=True)
class _FurnacePlan:
    model: WallModel
    scene: Scene
    scanner_model: ScannerModel
    frame: AxisFrame
    scanners: tuple[_Scanner, ...]
    azimuth_rad: np.ndarray
    zenith_rad: np.ndarray
    seed: int
    truth: dict
    n_scans: int
    #: spawn key prefix of the scans' noise (another one per epoch, ``epochs.py``)
    noise_key: tuple[int, ...] = (1,)
    #: (4, 4) survey error applied to the registrations, world' = R world + t in column form
    registration: np.ndarray | None = None

    @classmethod
    def build(cls, seed: int, scale: float, total_points: int) -> _FurnacePlan:
        rng = _layout_rng(seed)
        frame, bottom, tilt = _furnace_axis(rng)
        z_bottom = float(frame.to_cylindrical(bottom[None, :])[1][0])
        segments = furnace_segments(scale, z_bottom)
        distortion = _furnace_distortion(rng, scale, z_bottom)
        patches = _furnace_patches(rng, segments, scale)
        model = WallModel(segments, distortion, patches)
        wall = pack_wall(model)
        z_top = segments[-1].z_max
        pipes, platform = _furnace_occluders(rng, scale, z_bottom)
        scene = Scene(wall, z_bottom, z_top, pipes, platform)
        scanners = _furnace_scanners(rng, scale, frame, bottom, z_bottom, pipes, platform,
                                     wall.max_in_m, segments)
        azimuth, zenith = _furnace_grid(total_points)
        scanner_model = ScannerModel()

        truth: dict[str, Any] = {"preset": "furnace", "seed": seed, "scale": scale,
                                 "axis": frame.to_dict(),
                                 "axis_tilt_deg": float(np.degrees(tilt)),
                                 "wall_z_range_m": [float(z_bottom), float(z_top)]}
        truth.update(model.truth_parts())
        truth["noise_sigma_m"] = scanner_model.sigma_range_m
        truth["noise"] = "Gaussian along the ray (range)"
        truth["scanners"] = [
            {"position": [float(v) for v in sc.position_world],
             "frame_position_m": [float(v) for v in sc.position_local],
             "yaw_rad": sc.yaw_rad, "tilt_rad": list(sc.tilt_rad),
             "axes": sc.axes_world.tolist()}
            for sc in scanners
        ]
        truth["grid"] = {
            "kind": "azimuth-zenith", "columns": int(azimuth.size), "rows": int(zenith.size),
            "azimuth_start_rad": 0.0, "azimuth_step_rad": float(azimuth[1] - azimuth[0]),
            "zenith_start_rad": float(zenith[0]),
            "zenith_step_rad": float(zenith[1] - zenith[0]),
            "description": "scanner frame: column j at azimuth j * step (counter-clockwise from "
                           "+x), row i at zenith start + i * step (0 = straight up); point = "
                           "range (sin ze cos az, sin ze sin az, cos ze)",
        }
        truth["scanner_model"] = {
            "sigma_range_m": scanner_model.sigma_range_m, "dropout": scanner_model.dropout,
            "max_range_m": scanner_model.max_range_m,
            "min_cos_incidence": scanner_model.min_cos_incidence,
        }
        truth["occluders"] = {
            "floor_z_m": z_bottom,
            "pipes": [{"x_m": float(p[0]), "y_m": float(p[1]), "radius_m": float(p[2]),
                       "z_top_m": float(p[3])} for p in pipes],
            "platform": {"z_m": float(platform[0]), "inner_radius_m": float(platform[1]),
                         "outer_radius_m": float(platform[2])},
            "description": "x_m, y_m about the axis along e1, e2 of the map frame (the "
                           "scanners' frame_position_m likewise); pipes run parallel to the "
                           "axis from the floor",
        }
        truth["points"] = int(azimuth.size * zenith.size * FURNACE_SCANS)
        return cls(model, scene, scanner_model, frame, scanners, azimuth, zenith, seed,
                   truth, FURNACE_SCANS)

    def scan(self, index: int) -> SimScan:
        sc = self.scanners[index]
        e1, e2, ax = self.frame.basis()
        basis = np.stack([e1, e2, ax])
        rotation = basis @ sc.axes_world.T                  # scanner direction -> local
        shape = (self.azimuth_rad.shape[0], self.zenith_rad.shape[0])
        rng = _scan_rng(self.seed, index, self.noise_key)
        n_range = rng.standard_normal(shape, dtype=np.float32)
        n_int = rng.standard_normal(shape, dtype=np.float32)
        u_drop = rng.random(shape, dtype=np.float32)
        xyz, intensity, hit, _ = cast_scan(self.scene, self.scanner_model, sc.position_local,
                                           rotation, self.azimuth_rad, self.zenith_rad,
                                           n_range, n_int, u_drop)
        matrix = np.eye(4)
        matrix[:3, :3] = sc.axes_world
        matrix[3, :3] = sc.position_world
        if self.registration is not None:
            # world = p . M (row vectors), so world' = R world + t is M33 R^T and pos R^T + t
            rot, shift = self.registration[:3, :3], self.registration[:3, 3]
            matrix[:3, :3] = sc.axes_world @ rot.T
            matrix[3, :3] = sc.position_world @ rot.T + shift
        return SimScan(xyz, intensity, matrix, tuple(float(v) for v in matrix[3, :3]),
                       matrix[:3, :3].copy(), hit)
