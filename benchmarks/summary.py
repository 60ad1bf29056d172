"""Gather the benchmark results into ``benchmarks/results/summary.json`` (what the README quotes).

    python benchmarks/summary.py [--note TEXT]

Reads the files the other benchmarks wrote (``run-*.json``, ``-cold`` from ``bench_run.py
--cold``; ``ingest.json``, ``tiles.json``, ``table3.json``, ``table3-seeds.json``; a missing one
leaves its entries out)
and keeps, for each, the figures a reader compares: medians, per-core rates, stage times, peak
memory and the ratios between runs of the same session (1 -> 2 workers, all methods or each
method against nominal).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import RESULTS, WORK  # noqa: E402

FOUR = "nominal+strips+bspline+robust"


def _load(name: str) -> dict[str, Any] | None:
    path = RESULTS / f"{name}.json"
    return json.loads(path.read_text()) if path.exists() else None


def _run(result: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in result.items() if k not in ("by_workers", "machine")}


def summarise(note: str | None = None) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if note:
        out["_note"] = note
    ingest = _load("ingest")
    if ingest:
        out["ingest"] = ingest["runs"]
    for points in (20, 60):
        nominal = _load(f"run-nominal-{points}M")
        suffix = "" if points == 20 else f"_{points}M"
        if nominal:
            per = nominal["by_workers"]
            if "2" in per:
                out[f"run_2_workers{suffix}"] = per["2"]
            if "1" in per:
                out[f"run_1_worker{suffix}"] = per["1"]
            if "speedup_1_to_2" in nominal:
                out[f"speedup_1_to_2{suffix}"] = nominal["speedup_1_to_2"]
        four = _load(f"run-{FOUR}-{points}M")
        if four:
            out[f"run_all_four_methods{suffix}"] = _run(four)
            if nominal and "2" in nominal["by_workers"]:
                ratio = four["run_s_median"] / nominal["by_workers"]["2"]["run_s_median"]
                out[f"all_four_over_nominal{suffix}"] = round(ratio, 3)
                out[f"per_added_method{suffix}"] = round((ratio - 1.0) / 3.0, 3)
    paper_size = _load("run-nominal-446M")  # the paper's 446 M points (bench_run.py --points 446)
    if paper_size and "2" in paper_size.get("by_workers", {}):
        out["run_2_workers_446M"] = paper_size["by_workers"]["2"]
    cold = _load("run-nominal-446M-cold")  # the same with the PTX dropped from the page cache
    if cold and "2" in cold.get("by_workers", {}):
        out["run_2_workers_446M_cold"] = cold["by_workers"]["2"]
    each = _load("run-each-20M")
    if each:
        out["run_each_method_alone"] = _run(each)
    big = sorted(RESULTS.glob("run-nominal-20M-*mpx.json"))
    if big:
        out["run_large_map"] = _run(json.loads(big[-1].read_text()))
    for name in ("tiles", "table3"):
        data = _load(name)
        if data:
            out[name] = {k: v for k, v in data.items() if k != "machine"}
    seeds = _load("table3-seeds")
    if seeds:  # the counts over seeds, not every seed's scores
        out["table3_seeds"] = {k: seeds[k] for k in ("seeds", "counts", "markdown") if k in seeds}
    return relative_stores(out)


def relative_stores(obj: Any) -> Any:
    """``obj`` with every store path under the work folder given relative to it: the summary is
    committed, and must not carry the path of the checkout it was made in."""
    if isinstance(obj, dict):
        return {k: relative_stores(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [relative_stores(v) for v in obj]
    if isinstance(obj, str) and obj.startswith("/"):
        path = Path(obj)
        for root in (WORK.resolve(), WORK):
            if path.is_relative_to(root):
                return path.relative_to(root).as_posix()
        if "benchmarks/work/" in obj:  # made in another checkout
            return obj.split("benchmarks/work/", 1)[1]
    return obj


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--note", help="how the figures were taken (kept as _note)")
    args = ap.parse_args()
    data = summarise(args.note)
    path = RESULTS / "summary.json"
    path.write_text(json.dumps(data, indent=1) + "\n")
    print(f"wrote {path}: {', '.join(data)}", file=sys.stderr)


if __name__ == "__main__":
    main()
