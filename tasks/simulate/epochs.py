"""Simulated inspection campaigns: one as-built furnace scanned at several dates.

Every epoch is the ``furnace`` preset's furnace of the same seed (same profile, axis, as-built
distortion, pipes and platform) with the deterioration of its date:

- from one epoch to the next, each patch deepens by 1-3 cm (times ``min(scale, 1)``) with
  probability 0.6 and is otherwise unchanged; two new patches appear; at the second epoch one
  scaffolding patch is gone (repaired: the wall is back where it was built);
- the scanners stand at new positions (new draws of the preset's layout rule) and their noise
  is drawn afresh;
- the registration of epoch k > 0 is off by a rigid survey error T_k (world' = R_k world + t_k,
  about the furnace bottom: a turn of 0.03-0.07 degrees about the vertical, a tilt of ~0.01
  degrees and a shift of ~3 cm per axis), applied to the scans' registration matrices; epoch 0
  is the reference survey (T_0 = identity).

Each epoch's ``truth`` describes its wall in *its own* map frame, the frame of the axis as its
registration carries it: T_k maps the true axis onto the epoch's axis, so it moves map
coordinates by a turn ``alpha_k`` about the axis and a shift ``beta_k`` along it (theta' = theta +
alpha_k, z' = z + beta_k) and the truth's patches, segments and distortion are shifted so.
``change_truth`` holds, per pair (0, k), the true transform from epoch k's world to epoch 0's and
both walls in epoch 0's frame, so a change map in the baseline's frame can be scored
(``true_change``).

Random numbers: the layout is the preset's (``spawn_key=(0,)``); the evolution of the patches
``spawn_key=(2,)``, epoch k's registration error ``(5, k)``, its scanners ``(4, k)`` and scan i's
noise ``(3, k, i)``.
"""

from __future__ import annotations

import dataclasses
import datetime
from collections.abc import Mapping
from typing import Any

import numpy as np

from furnace_wall.tasks.frame import AxisFrame
from furnace_wall.tasks.profile import Segment, profile_radius
from furnace_wall.tasks.simulate.presets import (
    FURNACE_POINTS,
    SCALE_RANGE,
    Simulation,
    _check_points,
    _furnace_scanners,
    _FurnacePlan,
    _rotation_z,
    _small_tilt,
    _wrap_pi,
)
from furnace_wall.tasks.simulate.raycast import Scene
from furnace_wall.tasks.simulate.wall import (
    Distortion,
    DistortionTerm,
    Patch,
    WallModel,
    deterioration_radius,
    pack_wall,
)

MAX_EPOCHS = 10
#: years between campaigns; the last epoch is dated ``LAST_DATE``
EPOCH_YEARS = 2
LAST_DATE = datetime.date(2026, 5, 1)
GROW_PROBABILITY = 0.6
GROWTH_M = (0.01, 0.03)
NEW_PER_EPOCH = 2
TURN_DEG = (0.03, 0.07)
TILT_SIGMA_DEG = 0.01
SHIFT_SIGMA_M = 0.03


@dataclasses.dataclass(frozen=True, slots=True)
class EpochSeries:
    """The campaigns of one furnace: one :class:`Simulation` per epoch and the change truth."""

    epochs: tuple[Simulation, ...]
    dates: tuple[str, ...]
    change_truth: dict[str, Any]


def epoch_dates(n: int) -> tuple[str, ...]:
    """ISO dates of ``n`` campaigns ``EPOCH_YEARS`` apart, the last on ``LAST_DATE``."""
    return tuple(LAST_DATE.replace(year=LAST_DATE.year - EPOCH_YEARS * (n - 1 - k)).isoformat()
                 for k in range(n))


def _rng(seed: int, *key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=key))


def registration_error(seed: int, k: int, centre: np.ndarray) -> np.ndarray:
    """Epoch k's survey error as a (4, 4) matrix, world' = R world + t (column form), turning
    about ``centre`` (world metres); the identity for k = 0."""
    out = np.eye(4)
    if k == 0:
        return out
    rng = _rng(seed, 5, k)
    turn = np.radians(rng.uniform(*TURN_DEG)) * rng.choice([-1.0, 1.0])
    tx, ty = np.radians(rng.normal(0.0, TILT_SIGMA_DEG, 2))
    rot = _small_tilt(float(tx), float(ty)) @ _rotation_z(float(turn))
    shift = rng.normal(0.0, SHIFT_SIGMA_M, 3)
    out[:3, :3] = rot
    out[:3, 3] = centre + shift - rot @ centre
    return out


def frame_motion(frame: AxisFrame, transform: np.ndarray) -> tuple[AxisFrame, float, float]:
    """The axis carried by ``transform`` and the map-coordinate motion it makes: (axis',
    alpha_rad, beta_m) with theta' = theta + alpha and z' = z + beta for every wall point."""
    rot, shift = transform[:3, :3], transform[:3, 3]
    moved = AxisFrame.from_arrays(rot @ np.asarray(frame.point) + shift,
                                  rot @ np.asarray(frame.direction))
    e1, e2, d = frame.basis()
    p = np.asarray(frame.point) + 5.0 * d + 3.0 * e1 + 1.0 * e2
    th0, z0, _ = frame.to_cylindrical(p[None, :])
    th1, z1, _ = moved.to_cylindrical((rot @ p + shift)[None, :])
    return moved, _wrap_pi(float(th1[0] - th0[0])), float(z1[0] - z0[0])


def shifted_model(model: WallModel, alpha_rad: float, beta_m: float) -> WallModel:
    """The same wall in map coordinates theta + alpha, z + beta."""
    segs = []
    for s in model.segments:
        params = dict(s.params)
        if "center_z" in params:
            params["center_z"] += beta_m
        segs.append(Segment(s.type, s.z_min + beta_m, s.z_max + beta_m, params))
    d = model.distortion
    terms = tuple(DistortionTerm(t.amplitude_m, t.waves_theta,
                                 _wrap_pi(t.phase_theta_rad - t.waves_theta * alpha_rad),
                                 t.wavelength_z_m, t.phase_z_rad) for t in d.terms)
    patches = tuple(dataclasses.replace(p, theta_rad=float(np.mod(p.theta_rad + alpha_rad,
                                                                    2 * np.pi)),
                                        z_m=p.z_m + beta_m) for p in model.patches)
    return WallModel(tuple(segs), Distortion(terms, d.z_origin_m + beta_m, d.description),
                     patches)


def _fits(p: Patch, others: list[Patch], segments: tuple[Segment, ...], gap: float) -> bool:
    zz = np.linspace(p.z_m - 0.5 * p.height_m, p.z_m + 0.5 * p.height_m, 65)
    r_min = float(np.min(profile_radius(segments, zz)[0]))
    half = (0.5 * p.width_m + 0.5 * gap) / r_min
    return all(abs(p.z_m - q.z_m) >= 0.5 * (p.height_m + q.height_m) + gap
               or abs(_wrap_pi(p.theta_rad - q.theta_rad))
               >= half + (0.5 * q.width_m + 0.5 * gap) / r_min
               for q in others)


def evolve_patches(rng: np.random.Generator, patches: tuple[Patch, ...], every: list[Patch],
                   segments: tuple[Segment, ...], scale: float, step: int
                   ) -> tuple[Patch, ...]:
    """The next campaign's patches: some deepen, two new ones (clear of every patch the wall
    ever had, ``every``, which grows), and at ``step`` 1 one scaffolding patch is repaired."""
    d = min(scale, 1.0)
    out = []
    for p in patches:
        if rng.random() < GROW_PROBABILITY:
            # a patch stays at least 8 times as wide as deep, as the preset draws them
            depth = min(p.depth_m + rng.uniform(*GROWTH_M) * d, min(p.width_m, p.height_m) / 8)
            p = dataclasses.replace(p, depth_m=float(max(depth, p.depth_m)))
        out.append(p)
    if step == 1:
        scaffold = [i for i, p in enumerate(out) if p.sign < 0]
        if scaffold:
            out.pop(int(rng.choice(scaffold)))
    z0, z1 = segments[0].z_min, segments[-1].z_min
    margin = 0.4 * scale
    next_id = max(p.id for p in every) + 1
    for _ in range(NEW_PER_EPOCH):
        for _attempt in range(400):
            depth = rng.uniform(0.02, 0.08) * d
            lo = max(0.3 * d, 8.0 * depth)
            w, h = rng.uniform(lo, 1.2 * d), rng.uniform(lo, 1.2 * d)
            zc = rng.uniform(z0 + margin + 0.5 * h, z1 - margin - 0.5 * h)
            cand = Patch(next_id, int(rng.choice([-1, 1])), float(rng.uniform(0, 2 * np.pi)),
                         float(zc), float(w), float(h), float(depth))
            if _fits(cand, every, segments, 0.3 * d):
                out.append(cand)
                every.append(cand)
                next_id += 1
                break
    return tuple(out)


def pair_truth(model_b: WallModel, model_c: WallModel) -> list[dict[str, Any]]:
    """Per patch of either wall (same frame): its signed core depth in each, the change
    (current minus baseline, + = the wall moved away from the axis) and what happened."""
    b = {p.id: p.sign * p.depth_m for p in model_b.patches}
    c = {p.id: p.sign * p.depth_m for p in model_c.patches}
    out = []
    for pid in sorted(set(b) | set(c)):
        db, dc = b.get(pid, 0.0), c.get(pid, 0.0)
        if pid not in c:
            status = "repaired"
        elif pid not in b:
            status = "new"
        else:
            status = "stable" if abs(dc) - abs(db) < 1e-9 else "grown"
        out.append({"id": pid, "status": status, "depth_baseline_m": float(db),
                    "depth_current_m": float(dc), "change_m": float(dc - db)})
    return out


def wall_dict(model: WallModel) -> dict[str, Any]:
    """Segments, distortion and patches (geometry only: no areas) of a wall, as truth.json."""
    return {"segments": [s.to_dict() for s in model.segments],
            "distortion": model.distortion.to_dict(),
            "patches": [{"id": int(p.id), "kind": p.kind, "sign": int(p.sign),
                         "theta_rad": float(p.theta_rad), "z_m": float(p.z_m),
                         "width_m": float(p.width_m), "height_m": float(p.height_m),
                         "depth_m": float(p.depth_m)} for p in model.patches]}


def _truth_parts(model: WallModel, shifted: WallModel, cache: dict[tuple[int, float], dict]
                 ) -> dict[str, Any]:
    """``shifted.truth_parts()``, each patch's areas and volumes computed once: a turn and a
    shift of the map coordinates do not change them (they are the slow part of a patch's
    truth)."""
    out = wall_dict(shifted)
    records = []
    for p, q in zip(model.patches, shifted.patches, strict=True):
        key = (p.id, p.depth_m)
        if key not in cache:
            cache[key] = p.to_dict(model.segments, model.distortion)
        records.append({**cache[key], "theta_rad": float(q.theta_rad), "z_m": float(q.z_m)})
    out["patches"] = records
    return out


def true_change(theta_rad: np.ndarray, z_m: np.ndarray, pair: Mapping[str, Any]) -> np.ndarray:
    """True change (metres, current minus baseline along the normal, + = away from the axis)
    at points of the baseline's map frame, from a ``change_truth["pairs"]`` entry."""
    walls = [WallModel.from_truth(pair[k]) for k in ("baseline_wall", "current_wall")]
    return deterioration_radius(theta_rad, z_m, walls[1]) - deterioration_radius(theta_rad,
                                                                                 z_m, walls[0])


def simulate_epochs(preset: str, *, epochs: int, seed: int = 0, scale: float = 1.0,
                    points: int | None = None) -> EpochSeries:
    """Set up ``epochs`` campaigns of one furnace (the ``furnace`` preset only).

    Parameters
    ----------
    preset : str
        ``"furnace"``.
    epochs : int
        Number of campaigns, 2 to ``MAX_EPOCHS``.
    seed, scale, points
        As :func:`furnace_wall.tasks.simulate.simulate` (points per epoch).

    Returns
    -------
    EpochSeries
        The campaigns (their truths in their own frames), dates and change truth.

    Raises
    ------
    ValueError
        On another preset or an out-of-range epoch count, seed, scale or point count.
    """
    if preset != "furnace":
        raise ValueError(f"epochs are simulated for the furnace preset only, not {preset!r}")
    if isinstance(epochs, bool) or not isinstance(epochs, int) or not 2 <= epochs <= MAX_EPOCHS:
        raise ValueError(f"epochs {epochs!r} is not an integer in [2, {MAX_EPOCHS}]")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed {seed!r} is not a non-negative integer")
    if not SCALE_RANGE[0] <= float(scale) <= SCALE_RANGE[1]:
        raise ValueError(f"scale {scale!r} is not in [{SCALE_RANGE[0]}, {SCALE_RANGE[1]}]")
    total = (int(round(FURNACE_POINTS * scale**2)) if points is None
             else _check_points(points, 12 * 64))
    base = _FurnacePlan.build(seed, float(scale), total)
    dates = epoch_dates(epochs)
    frame = base.frame
    bottom = np.asarray(frame.point)
    scene0 = base.scene
    evo = _rng(seed, 2)
    models = [base.model]
    every = list(base.model.patches)
    for k in range(1, epochs):
        patches = evolve_patches(evo, models[-1].patches, every, base.model.segments,
                                 float(scale), k)
        models.append(dataclasses.replace(models[-1], patches=patches))

    sims = []
    motions = []
    cache = {(p["id"], p["depth_m"]): p for p in base.truth["patches"]}
    for k, model in enumerate(models):
        wall = pack_wall(model)
        scene = Scene(wall, scene0.z_bottom_m, scene0.z_top_m, scene0.pipes, scene0.platform)
        scanners = base.scanners if k == 0 else _furnace_scanners(
            _rng(seed, 4, k), float(scale), frame, bottom, scene0.z_bottom_m, scene0.pipes,
            scene0.platform, wall.max_in_m, model.segments)
        reg = registration_error(seed, k, bottom)
        moved, alpha, beta = frame_motion(frame, reg)
        motions.append((reg, alpha, beta))
        truth = dict(base.truth)
        truth.update(_truth_parts(model, shifted_model(model, alpha, beta), cache))
        truth["axis"] = moved.to_dict()
        truth["wall_z_range_m"] = [v + beta for v in base.truth["wall_z_range_m"]]
        truth["scanners"] = [
            {"position": [float(v) for v in reg[:3, :3] @ sc.position_world + reg[:3, 3]],
             "frame_position_m": [float(v) for v in sc.position_local],
             "yaw_rad": sc.yaw_rad, "tilt_rad": list(sc.tilt_rad),
             "axes": (sc.axes_world @ reg[:3, :3].T).tolist()}
            for sc in scanners]
        truth["epoch"] = {
            "index": k, "date": dates[k],
            "registration_error": {"matrix": reg.tolist(), "frame_turn_rad": alpha,
                                   "frame_shift_m": beta,
                                   "description": "world' = R world + t (column form) "
                                                  "applied to every scan's registration; "
                                                  "theta' = theta + frame_turn_rad, z' = z + "
                                                  "frame_shift_m"},
            "occluders_frame": "the occluders are given in epoch 0's map frame",
        }
        plan = dataclasses.replace(base, model=model, scene=scene, scanners=scanners,
                                   truth=truth, noise_key=(3, k),
                                   registration=None if k == 0 else reg)
        sims.append(Simulation("furnace", seed, truth, base.n_scans, plan))

    pairs = []
    reg0, a0, b0 = motions[0]
    for k in range(1, epochs):
        reg, a, b = motions[k]
        to_base = reg0 @ np.linalg.inv(reg)
        years = (datetime.date.fromisoformat(dates[k])
                 - datetime.date.fromisoformat(dates[0])).days / 365.25
        pairs.append({
            "baseline": 0, "current": k, "years": years,
            "transform": to_base.tolist(),
            "transform_description": "current world to baseline world, x_b = R x_c + t "
                                     "(column form)",
            "frame_turn_rad": a0 - a, "frame_shift_m": b0 - b,
            "patches": pair_truth(models[0], models[k]),
            "baseline_wall": wall_dict(shifted_model(models[0], a0, b0)),
            "current_wall": wall_dict(shifted_model(models[k], a0, b0)),
        })
    change = {"preset": "furnace", "seed": seed, "scale": float(scale), "dates": list(dates),
              "frame": "every wall and patch position in the baseline's (epoch 0's) map frame",
              "pairs": pairs}
    return EpochSeries(tuple(sims), dates, change)
