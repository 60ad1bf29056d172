"""The paper's Table 3 and beyond: every method on the paper presets (and the furnace preset).

    python benchmarks/table3.py [--seed 1] [--furnace-points 4000000] [--no-furnace]

Simulates ``paper-none``, ``paper-small`` and ``paper-large`` (500 x 500 points, 3 mm noise,
1-9 cm patches) and, unless ``--no-furnace``, the ``furnace`` preset; runs all four methods on
each; scores them with ``furnace evaluate``; prints a Markdown table and writes
``benchmarks/results/table3.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import WORK, write_results  # noqa: E402

METHODS = ("nominal", "strips", "bspline", "robust")


def run_preset(preset: str, seed: int, points: int | None, scale: float) -> dict:
    from furnace_wall.pipeline.config import load_job
    from furnace_wall.pipeline.evaluate import evaluate_store
    from furnace_wall.pipeline.job import run_job
    from furnace_wall.pipeline.runner import Runner
    from furnace_wall.pipeline.simulate import write_simulation
    from furnace_wall.pipeline.tuning import tune_driver

    out = WORK / f"table3-{preset}-s{seed}"
    files = write_simulation(out, preset=preset, seed=seed, points=points, scale=scale)
    cfg = load_job(str(files.job), env={})
    cfg = dataclasses.replace(cfg, methods=METHODS)
    t0 = time.perf_counter()
    tune_driver("threads")  # as the command line does
    with Runner("threads") as runner:
        run_job(cfg, runner, force=True)
    seconds = time.perf_counter() - t0
    scores = evaluate_store(cfg.store, str(files.truth))
    return {"preset": preset, "seconds": round(seconds, 1), "store": cfg.store,
            "methods": {m: _summary(s) for m, s in scores["methods"].items()}}


def _summary(score: dict) -> dict:
    out = {k: v for k, v in score.items() if k != "per_patch"}
    if "regions" in out:
        out["regions"] = {k: v for k, v in out["regions"].items() if k != "per_patch"}
    return out


def markdown(rows: list[dict]) -> str:
    head = "| method | " + " | ".join(r["preset"] for r in rows) + " |"
    sep = "|---|" + "---|" * len(rows)
    lines = [head, sep]
    for m in METHODS:
        cells = []
        for r in rows:
            s = r["methods"][m]
            paper = "" if r["preset"] == "furnace" else f" (paper's criterion: {s['paper_verdict']})"
            cell = (f"**{s['verdict']}**{paper}: recall {s['recall']:.2f}, false alarm "
                    f"{100 * s['false_alarm']:.2f} %, depth error "
                    f"{1000 * s['depth_error_m']:.1f} mm")
            if r["preset"] == "furnace" and s.get("false_red_top") is not None:
                cell += f", false red at the top {100 * s['false_red_top']:.2f} %"
            cells.append(cell)
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    for r in rows:
        regs = {m: s.get("regions") for m, s in r["methods"].items()}
        if not any(v and v["patches_past_depth"] for v in regs.values()):
            continue
        lines += ["", f"Regions on `{r['preset']}` (patches deeper than the repair depth "
                      f"{next(v for v in regs.values() if v)['min_depth_m']} m against truth.json; "
                      "errors are medians of |measured / true - 1|):", "",
                  "| method | patches with a region | regions over no patch | area error | "
                  "volume error |", "|---|---|---|---|---|"]
        for m in METHODS:
            v = regs.get(m)
            if v:
                lines.append(f"| {m} | {v['matched']} / {v['patches_past_depth']} | "
                             f"{v['unmatched_regions']} | {100 * v['area_error_median']:.1f} % | "
                             f"{100 * v['volume_error_median']:.1f} % |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--furnace-points", type=int, default=4_000_000)
    ap.add_argument("--furnace-scale", type=float, default=1.0)
    ap.add_argument("--no-furnace", action="store_true")
    args = ap.parse_args()
    rows = [run_preset(p, args.seed, None, 1.0)
            for p in ("paper-none", "paper-small", "paper-large")]
    if not args.no_furnace:
        rows.append(run_preset("furnace", args.seed, args.furnace_points, args.furnace_scale))
    table = markdown(rows)
    print(table)
    write_results("table3", {"seed": args.seed, "rows": rows, "markdown": table})


if __name__ == "__main__":
    main()
