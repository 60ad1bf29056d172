"""The furnace simulator's compute: the true wall, the ray caster and the presets."""

from furnace_wall.tasks.simulate.presets import PRESETS, SimScan, Simulation, paper_model, simulate
from furnace_wall.tasks.simulate.raycast import HIT_NAMES, ScannerModel, Scene, cast_scan
from furnace_wall.tasks.simulate.wall import (
    CORE_FRACTION,
    Distortion,
    DistortionTerm,
    Patch,
    WallArrays,
    WallModel,
    deterioration_radius,
    distortion_radius,
    pack_wall,
    patch_area_volume,
    patch_masks,
    true_deterioration,
    wall_radius,
    wall_radius_jit,
)

__all__ = [
    "CORE_FRACTION",
    "HIT_NAMES",
    "PRESETS",
    "Distortion",
    "DistortionTerm",
    "Patch",
    "Scene",
    "ScannerModel",
    "SimScan",
    "Simulation",
    "WallArrays",
    "WallModel",
    "cast_scan",
    "deterioration_radius",
    "distortion_radius",
    "pack_wall",
    "paper_model",
    "patch_area_volume",
    "patch_masks",
    "simulate",
    "true_deterioration",
    "wall_radius",
    "wall_radius_jit",
]
