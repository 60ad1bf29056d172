"""Detection with level 0 filled between the points, against the measured pixels alone.

    python benchmarks/fill_eval.py [--seeds 0-2] [--furnace-points 1000000]

Each preset and seed is simulated and run once with all four methods; ``furnace evaluate``
scores the map as stored (filled) and with ``--measured-only`` (the pixels points fell in: the
map as rasterised, before the fill; regions are found on those pixels either way). Prints one
Markdown table (measured -> filled per cell) and writes ``benchmarks/results/fill-eval.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import WORK, write_results  # noqa: E402
from table3 import METHODS, PRESETS, parse_seeds  # noqa: E402


def run_one(preset: str, seed: int, points: int | None, scale: float) -> dict:
    from furnace_wall.pipeline.config import load_job
    from furnace_wall.pipeline.evaluate import evaluate_store
    from furnace_wall.pipeline.job import run_job
    from furnace_wall.pipeline.runner import Runner
    from furnace_wall.pipeline.simulate import write_simulation
    from furnace_wall.pipeline.tuning import tune_driver

    out = WORK / f"fill-{preset}-s{seed}"
    if out.exists():
        shutil.rmtree(out)
    files = write_simulation(out, preset=preset, seed=seed, points=points, scale=scale)
    cfg = dataclasses.replace(load_job(str(files.job), env={}), methods=METHODS)
    tune_driver("threads")
    with Runner("threads") as runner:
        run_job(cfg, runner, force=True)
    scores = {kind: evaluate_store(cfg.store, str(files.truth), measured_only=kind == "measured")
              for kind in ("measured", "filled")}
    shutil.rmtree(out)
    keep = ("found", "patches", "false_alarm", "depth_error_m", "verdict", "paper_verdict")
    return {kind: {m: {k: s["methods"][m][k] for k in keep} for m in METHODS}
            for kind, s in scores.items()}


def cell(rows: list[dict], method: str) -> str:
    def fig(kind: str) -> tuple[str, str, str, str]:
        s = [r[kind][method] for r in rows]
        found = statistics.median(x["found"] for x in s)
        fa = statistics.median(100 * x["false_alarm"] for x in s)
        err = statistics.median(1000 * x["depth_error_m"] for x in s)
        strict = sum(x["verdict"] == "Detected" for x in s)
        return f"{found:g}/{s[0]['patches']}", f"{fa:.2f} %", f"{err:.1f} mm", f"{strict}"
    a, b = fig("measured"), fig("filled")
    return " / ".join(f"{x} -> {y}" for x, y in zip(a, b, strict=True))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-2")
    ap.add_argument("--furnace-points", type=int, default=1_000_000)
    ap.add_argument("--furnace-scale", type=float, default=0.5)
    args = ap.parse_args()
    seeds = parse_seeds(args.seeds)
    runs: dict[str, list[dict]] = {}
    for preset in (*PRESETS, "furnace"):
        points, scale = (args.furnace_points, args.furnace_scale) if preset == "furnace" \
            else (None, 1.0)
        runs[preset] = [run_one(preset, s, points, scale) for s in seeds]
        print(f"{preset}: done", flush=True)
    n = len(seeds)
    print(f"\nmedian over seeds {args.seeds}, measured pixels -> filled level 0: patches found / "
          f"false alarms / median depth error / seeds of {n} with the strict verdict\n")
    print("| method | " + " | ".join(runs) + " |")
    print("|---|" + "---|" * len(runs))
    for m in METHODS:
        print(f"| {m} | " + " | ".join(cell(rows, m) for rows in runs.values()) + " |")
    write_results("fill-eval", {"seeds": seeds, "furnace_points": args.furnace_points,
                                "furnace_scale": args.furnace_scale, "runs": runs})


if __name__ == "__main__":
    main()
