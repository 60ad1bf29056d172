"""The paper's Table 3 and beyond: every method on the paper presets (and the furnace preset).

    python benchmarks/table3.py [--seed 1] [--furnace-points 4000000] [--no-furnace]
    python benchmarks/table3.py --seeds 1-10 [--no-furnace]

Simulates ``paper-none``, ``paper-small`` and ``paper-large`` (500 x 500 points, 3 mm noise,
1-9 cm patches) and, unless ``--no-furnace``, the ``furnace`` preset; runs all four methods on
each; scores them with ``furnace evaluate``.

With ``--seed`` it prints one seed's Markdown table and writes ``benchmarks/results/table3.json``.
With ``--seeds A-B`` it runs every seed from A to B and reports each cell (preset x method) as
"k of n detect" by the paper's criterion (``paper_verdict``: every patch found), with the strict
verdict (every patch found and under 1 % false alarms) beside it; ``robust``, the method that
claims more than the paper, is counted by the strict verdict. The per-seed scores go to
``benchmarks/results/table3-seeds.json`` as each seed finishes, so an interrupted run resumes
from the seeds it has.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import RESULTS, WORK, write_results  # noqa: E402

METHODS = ("nominal", "strips", "bspline", "robust")


PRESETS = ("paper-none", "paper-small", "paper-large")
#: the method held to the strict verdict in the seeds table: it claims more than the paper
STRICT_METHODS = ("robust",)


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
    # the store by its name under the work folder: results must not depend on the checkout's path
    store = Path(cfg.store).resolve().relative_to(WORK.resolve()).as_posix()
    return {"preset": preset, "seconds": round(seconds, 1), "store": store,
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


def parse_seeds(text: str) -> list[int]:
    """``"1-10"`` -> 1..10; ``"3"`` -> [3]; ``"1,4,7"`` -> [1, 4, 7]."""
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out += range(int(lo), int(hi or lo) + 1)
    return out


def seed_counts(per_seed: dict[str, list[dict]]) -> dict:
    """Per preset and method over the seeds run: how many detect by the paper's criterion and by
    the strict verdict, and the seeds where each failed."""
    counts: dict = {}
    for seed, rows in sorted(per_seed.items(), key=lambda kv: int(kv[0])):
        for r in rows:
            for m, s in r["methods"].items():
                c = counts.setdefault(r["preset"], {}).setdefault(
                    m, {"seeds": 0, "paper": 0, "strict": 0, "paper_failed": [],
                        "strict_failed": [], "found_min": None, "patches": s["patches"],
                        "false_alarm_max": 0.0})
                c["seeds"] += 1
                c["paper"] += s["paper_verdict"] == "Detected"
                c["strict"] += s["verdict"] == "Detected"
                if s["paper_verdict"] != "Detected":
                    c["paper_failed"].append(int(seed))
                if s["verdict"] != "Detected":
                    c["strict_failed"].append(int(seed))
                c["found_min"] = s["found"] if c["found_min"] is None else min(c["found_min"],
                                                                              s["found"])
                c["false_alarm_max"] = max(c["false_alarm_max"], s["false_alarm"])
    return counts


def seeds_markdown(counts: dict) -> str:
    presets = list(counts)
    lines = ["| method | " + " | ".join(presets) + " |", "|---|" + "---|" * len(presets)]
    for m in METHODS:
        cells = []
        for p in presets:
            c = counts[p][m]
            n = c["seeds"]
            if m in STRICT_METHODS:
                cells.append(f"**{c['strict']} of {n}** strict (paper's: {c['paper']} of {n})")
            else:
                cells.append(f"**{c['paper']} of {n}** (strict: {c['strict']} of {n})")
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def run_seeds(seeds: list[int], args: argparse.Namespace) -> None:
    path = RESULTS / "table3-seeds.json"
    done: dict[str, list[dict]] = {}
    if path.exists():
        done = json.loads(path.read_text()).get("per_seed", {})
    presets = PRESETS + (() if args.no_furnace else ("furnace",))
    for seed in seeds:
        rows = done.get(str(seed), [])
        have = {r["preset"] for r in rows}
        if have >= set(presets):
            continue
        for p in (p for p in presets if p not in have):
            furnace = p == "furnace"
            t0 = time.perf_counter()
            rows.append(run_preset(p, seed, args.furnace_points if furnace else None,
                                   args.furnace_scale if furnace else 1.0))
            # every seed's scans and store are large; only the scores are kept
            shutil.rmtree(WORK / f"table3-{p}-s{seed}", ignore_errors=True)
            print(f"seed {seed} {p}: {time.perf_counter() - t0:.1f} s", file=sys.stderr)
            done[str(seed)] = rows
            counts = seed_counts(done)
            write_results("table3-seeds", {
                "seeds": sorted(int(k) for k in done), "furnace_points": args.furnace_points,
                "counts": counts, "markdown": seeds_markdown(counts), "per_seed": done})
    print(seeds_markdown(seed_counts({k: v for k, v in done.items() if int(k) in seeds})))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--seeds", type=parse_seeds, default=None,
                    help="a range of seeds, e.g. 1-10: report each cell as k of n detect")
    ap.add_argument("--furnace-points", type=int, default=4_000_000)
    ap.add_argument("--furnace-scale", type=float, default=1.0)
    ap.add_argument("--no-furnace", action="store_true")
    args = ap.parse_args()
    if args.seeds:
        run_seeds(args.seeds, args)
        return
    rows = [run_preset(p, args.seed, None, 1.0) for p in PRESETS]
    if not args.no_furnace:
        rows.append(run_preset("furnace", args.seed, args.furnace_points, args.furnace_scale))
    table = markdown(rows)
    print(table)
    write_results("table3", {"seed": args.seed, "rows": rows, "markdown": table})


if __name__ == "__main__":
    main()
