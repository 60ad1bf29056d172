"""Change between campaigns against the simulator's truth: quality and time of `furnace compare`.

For each seed: two campaigns of the ``furnace`` preset two years apart (``write_epochs``), each
run through the pipeline (``robust`` reference), compared, and scored against the change truth
(``furnace_wall.pipeline.evaluate_change``: the change map, and the region table's statuses
against the patches'). Writes ``benchmarks/results/change.json``.

    python benchmarks/bench_change.py --seeds 1 2 --scale 0.3 --points 300000 --work /tmp/bench-change
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from furnace_wall.pipeline.config import load_job
from furnace_wall.pipeline.evaluate_change import score_change, score_regions
from furnace_wall.pipeline.job import run_job
from furnace_wall.pipeline.runner import Runner
from furnace_wall.pipeline.simulate import write_epochs
from furnace_wall.pipeline.stages.compare import run_compare

BARS = {"recall_1cm": ">= 1.0 (every true change of 1 cm or more)",
        "false_significant": "<= 0.005", "median_error_m": "<= 0.002",
        "transform_error_m": "<= 0.002", "transform_error_deg": "<= 0.005"}


def one_seed(work: Path, seed: int, scale: float, points: int, scheduler: str) -> dict:
    root = work / f"seed{seed}"
    files = write_epochs(root, preset="furnace", epochs=2, seed=seed, scale=scale, points=points)
    stores = []
    times = {}
    with Runner(scheduler) as runner:
        for k, f in enumerate(files.epochs):
            cfg = load_job(str(f.job))
            t0 = time.perf_counter()
            run_job(cfg, runner, force=True)
            times[f"run_epoch{k}_s"] = time.perf_counter() - t0
            stores.append(cfg.store)
        out = str(root / "change.zarr")
        t0 = time.perf_counter()
        run_compare(stores[0], stores[1], out, runner, force=True)
        times["compare_s"] = time.perf_counter() - t0
    truth = json.loads(files.change_truth.read_text())
    base_truth = json.loads(files.epochs[0].truth.read_text())
    score = score_change(out, stores[0], truth, base_truth, 0)
    score.pop("alignment")
    regions = score_regions(out, stores[0], truth, base_truth, 0)
    score["regions_eligible"] = regions["eligible"]
    score["regions_found"] = regions["eligible_found"]
    score["regions_status_agree"] = regions["status_agree"]
    score["region_patches"] = regions["patches"]
    return {"seed": seed, **score, **times}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--scale", type=float, default=0.3)
    ap.add_argument("--points", type=int, default=300_000)
    ap.add_argument("--scheduler", default="threads")
    ap.add_argument("--work", type=Path, default=Path("bench-change"))
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "change.json")
    args = ap.parse_args()
    rows = [one_seed(args.work, s, args.scale, args.points, args.scheduler) for s in args.seeds]
    result = {"scale": args.scale, "points_per_epoch": args.points, "bars": BARS, "seeds": rows}
    args.out.write_text(json.dumps(result, indent=1))
    keys = ["recall_1cm", "patches_found", "patches_1cm", "false_significant", "median_error_m",
            "median_error_changed_m", "transform_error_m", "transform_error_deg",
            "regions_eligible", "regions_status_agree", "compare_s"]
    print("seed " + " ".join(f"{k:>22}" for k in keys))
    for r in rows:
        print(f"{r['seed']:>4} " + " ".join(f"{r[k]:>22.5g}" for k in keys))


if __name__ == "__main__":
    main()
