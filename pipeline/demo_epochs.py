"""``furnace demo --epochs N``: campaigns of one simulated furnace end to end.

Simulates N campaigns two years apart (``write_epochs``), runs each, compares every later one
with the first (``run_compare``: the change map, its quicklook and the region table), follows
the regions through all of them (``region_history``: ``history.csv`` and ``history.png``) and
scores the change against the simulator's truth.
"""

from __future__ import annotations

import importlib.util
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from furnace_wall.pipeline.config import load_job
from furnace_wall.pipeline.evaluate_change import score_change, score_regions
from furnace_wall.pipeline.history import format_history, region_history
from furnace_wall.pipeline.job import run_job
from furnace_wall.pipeline.runner import Runner
from furnace_wall.pipeline.simulate import write_epochs
from furnace_wall.pipeline.stages.compare import run_compare

#: the demo's small furnace: a few minutes' worth of campaigns on two cores
SCALE = 0.3
POINTS = 300_000


@dataclass
class EpochsDemo:
    """What the demo made: the campaign stores, the change stores with their compare
    summaries and scores, the history rows and the files written."""

    stores: list[str]
    changes: list[str] = field(default_factory=list)
    infos: list[dict[str, Any]] = field(default_factory=list)
    scores: list[dict[str, Any]] = field(default_factory=list)
    region_scores: list[dict[str, Any]] = field(default_factory=list)
    history: list[dict[str, Any]] = field(default_factory=list)
    files: dict[str, str] = field(default_factory=dict)


def run_epochs_demo(out: Path, runner: Runner, *, epochs: int = 3, seed: int = 1,
                    scale: float = SCALE, points: int = POINTS, progress: Any = None
                    ) -> EpochsDemo:
    """Simulate, run, compare, follow and score; files under ``out``."""
    out = Path(out)
    files = write_epochs(out, preset="furnace", epochs=epochs, seed=seed, scale=scale,
                         points=points, progress=progress)
    stores = []
    for f in files.epochs:
        cfg = load_job(str(f.job))
        run_job(cfg, runner, force=True)
        stores.append(cfg.store)
    demo = EpochsDemo(stores)
    truth = json.loads(files.change_truth.read_text())
    base_truth = json.loads(files.epochs[0].truth.read_text())
    for k in range(1, len(stores)):
        change = str(out / f"change-0-{k}.zarr")
        info = run_compare(stores[0], stores[k], change, runner, force=True)
        demo.changes.append(change)
        demo.infos.append(info)
        demo.files[f"quicklook 0-{k}"] = str(Path(change) / "quicklook" / f"{info['pair']}.png")
        s = score_change(change, stores[0], truth, base_truth, k - 1)
        s.pop("alignment", None)
        demo.scores.append(s)
        demo.region_scores.append(score_regions(change, stores[0], truth, base_truth, k - 1))
    rows, _info = region_history(stores, runner)
    demo.history = rows
    csv_path = out / "history.csv"
    csv_path.write_text(format_history(rows, "csv"))
    demo.files["history table"] = str(csv_path)
    if importlib.util.find_spec("matplotlib") is not None:
        from furnace_wall.storage.plots import history_png

        png = out / "history.png"
        png.write_bytes(history_png(rows, title="region depth, simulated campaigns"))
        demo.files["history plot"] = str(png)
    return demo


def history_grid(rows: list[dict[str, Any]]) -> tuple[list[str], list[list[str]]]:
    """The history as one line a track: track, kind, then the largest depth (mm) at each date
    ('-' not yet, 'repaired')."""
    dates = sorted({str(r["date"]) for r in rows})
    tracks: dict[int, dict[str, Any]] = {}
    for r in rows:
        t = tracks.setdefault(int(r["track"]), {"kind": r["kind"], "cells": {}})
        d = r["max_depth_m"]
        t["cells"][str(r["date"])] = ("repaired" if r["status"] == "repaired"
                                      else f"{1000 * float(d):.1f}")
    header = ["track", "kind", *dates]
    lines = [[str(t), v["kind"], *[v["cells"].get(d, "-") for d in dates]]
             for t, v in sorted(tracks.items())]
    return header, lines
