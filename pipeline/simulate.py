"""``furnace simulate``: a simulated furnace written as real PTX or E57 files, truth.json and
job.toml.

The formats hold the same scans: PTX text with 6 decimals; E57 structured (every grid cell a
record with its row and column index, missing returns flagged invalid, as a scanner's own
export) or unstructured (only the valid points, no indices, as software writes a registered
scan), both with the coordinates rounded to the same 6 decimals and the registration as the
scan's pose, so a store made from either equals the PTX one within float32.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from furnace_wall.pipeline.config import job_toml
from furnace_wall.pipeline.inputs import check_simulation_out
from furnace_wall.storage.e57 import E57Write, write_e57
from furnace_wall.storage.errors import JobError
from furnace_wall.storage.ptx import PTXScan, write_ptx
from furnace_wall.tasks.pose import matrix_quaternion
from furnace_wall.tasks.simulate import PRESETS, simulate

#: what ``--format`` takes: the file format of the scans written
FORMATS = ("ptx", "e57", "e57-unstructured")


@dataclass(frozen=True, slots=True)
class SimulationFiles:
    out: Path
    scans: list[Path]
    truth: Path
    job: Path
    points: int


def write_simulation(
    out: str | os.PathLike[str],
    *,
    preset: str,
    seed: int = 0,
    scale: float = 1.0,
    points: int | None = None,
    methods: list[str] | None = None,
    progress: Any = None,
    file_format: str = "ptx",
) -> SimulationFiles:
    """Simulate ``preset`` and write ``OUT/scans/*.ptx`` (or ``*.e57``: ``file_format`` one of
    :data:`FORMATS`), ``OUT/truth.json``, ``OUT/job.toml``."""
    if file_format not in FORMATS:
        raise JobError(f"unknown --format {file_format!r} (known: {', '.join(FORMATS)})")
    if preset not in PRESETS:
        raise JobError(f"unknown preset {preset!r} (known: {', '.join(PRESETS)})")
    if not scale > 0:
        raise JobError(f"--scale must be > 0, not {scale}")
    if points is not None and points < 1000:
        raise JobError(f"--points must be at least 1000, not {points}")
    out = Path(out)
    check_simulation_out(out)  # it rewrites only a folder of its own (or a new or empty one)
    (out / "scans").mkdir(parents=True, exist_ok=True)
    try:
        sim = simulate(preset, seed=seed, scale=scale, points=points)
    except ValueError as exc:  # a preset's own limits (the paper wall's fixed size, say)
        raise JobError(f"{preset}: {exc}") from None
    paths: list[Path] = []
    total = 0
    ctx = progress.stage("simulate", sim.n_scans) if progress is not None else None
    advance = ctx.__enter__() if ctx is not None else (lambda: None)
    try:
        for i, scan in enumerate(sim.scans()):
            if file_format == "ptx":
                path = out / "scans" / f"scan-{i:02d}.ptx"
                write_ptx(str(path), [PTXScan(
                    xyz=scan.xyz, intensity=scan.intensity, matrix=scan.matrix,
                    scanner_position=scan.scanner_position, scanner_axes=scan.scanner_axes)])
            else:
                path = out / "scans" / f"scan-{i:02d}.e57"
                m = np.asarray(scan.matrix, dtype=np.float64)
                write_e57(str(path), [E57Write(
                    xyz=scan.xyz, intensity=scan.intensity,
                    rotation=tuple(matrix_quaternion(m[:3, :3].T)),
                    translation=tuple(m[3, :3]), name=f"scan {i:02d}")],
                    structured=file_format == "e57")
            paths.append(path)
            total += int(scan.xyz.shape[0] * scan.xyz.shape[1])
            advance()
    finally:
        if ctx is not None:
            ctx.__exit__(None, None, None)
    truth = out / "truth.json"
    _write_json_whole(truth, sim.truth)
    job = out / "job.toml"
    name = f"{preset}-seed{seed}"
    job.write_text(job_toml({
        "name": name,
        "scans": [f"scans/{p.name}" for p in paths],
        "store": f"{name}.zarr",
        "methods": methods or ["nominal"],
        "seed": seed,
    }))
    return SimulationFiles(out, paths, truth, job, total)


@dataclass(frozen=True, slots=True)
class EpochFiles:
    out: Path
    epochs: list[SimulationFiles]
    change_truth: Path


def write_epochs(
    out: str | os.PathLike[str],
    *,
    preset: str,
    epochs: int,
    seed: int = 0,
    scale: float = 1.0,
    points: int | None = None,
    methods: list[str] | None = None,
    progress: Any = None,
) -> EpochFiles:
    """Simulate ``epochs`` campaigns of one furnace: ``OUT/epoch-<k>/`` as ``write_simulation``
    writes one (its job file dated ``[job] date``) and ``OUT/change-truth.json``."""
    import datetime

    from furnace_wall.tasks.simulate.epochs import simulate_epochs

    if points is not None and points < 1000:
        raise JobError(f"--points must be at least 1000, not {points}")
    try:
        series = simulate_epochs(preset, epochs=epochs, seed=seed, scale=scale, points=points)
    except ValueError as exc:
        raise JobError(f"--epochs: {exc}") from None
    out = Path(out)
    written = []
    # the repair depth scaled as the patches' depths are, so that a small furnace has regions
    # to follow from campaign to campaign
    from furnace_wall.tasks.regions import DEFAULT_MIN_DEPTH_M

    tables = ({"regions": {"min_depth_m": round(DEFAULT_MIN_DEPTH_M * scale, 4)}}
              if scale < 1.0 else None)
    for k, sim in enumerate(series.epochs):
        name = f"{preset}-seed{seed}-epoch{k}"
        written.append(_write_files(out / f"epoch-{k}", sim, name, methods or ["robust"],
                                    datetime.date.fromisoformat(series.dates[k]), progress,
                                    furnace=f"{preset}-seed{seed}", tables=tables))
    change = out / "change-truth.json"
    _write_json_whole(change, series.change_truth)
    return EpochFiles(out, written, change)


def _write_files(out: Path, sim: Any, name: str, methods: list[str], date: Any,
                 progress: Any, furnace: str | None = None,
                 tables: dict[str, dict[str, Any]] | None = None) -> SimulationFiles:
    """One campaign's scans, truth.json and dated job.toml under ``out``."""
    (out / "scans").mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    total = 0
    ctx = progress.stage(f"simulate {out.name}", sim.n_scans) if progress is not None else None
    advance = ctx.__enter__() if ctx is not None else (lambda: None)
    try:
        for i, scan in enumerate(sim.scans()):
            path = out / "scans" / f"scan-{i:02d}.ptx"
            write_ptx(str(path), [PTXScan(
                xyz=scan.xyz, intensity=scan.intensity, matrix=scan.matrix,
                scanner_position=scan.scanner_position, scanner_axes=scan.scanner_axes)])
            paths.append(path)
            total += int(scan.xyz.shape[0] * scan.xyz.shape[1])
            advance()
    finally:
        if ctx is not None:
            ctx.__exit__(None, None, None)
    truth = out / "truth.json"
    _write_json_whole(truth, sim.truth)
    job = out / "job.toml"
    job.write_text(job_toml({
        "name": name,
        "scans": [f"scans/{p.name}" for p in paths],
        "store": f"{name}.zarr",
        "methods": methods,
        "seed": sim.seed,
        "date": date,
        **({"furnace": furnace} if furnace else {}),
    }, tables))
    return SimulationFiles(out, paths, truth, job, total)


def _write_json_whole(path: Path, obj: Any) -> None:
    """Write ``path`` whole or not at all (a temporary file renamed into place)."""
    tmp = path.with_suffix(".json.partial")
    tmp.write_text(json.dumps(obj, indent=1))
    tmp.replace(path)
