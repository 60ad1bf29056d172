"""The score of a cosmic-ray session, and its surviving mutants, one line each.

    python benchmarks/mutation/score.py SESSION.sqlite [--json]

killed: the tests failed (or timed out, or the mutant could not be imported: "incompetent");
skipped: mutants inside type annotations (``skip_annotations.py``), not run; survived: the
tests passed. score = killed / (killed + survived). cosmic-ray's own ``cr-rate`` counts skipped
mutants as killed; this does not.
"""

from __future__ import annotations

import json
import signal
import sys

from cosmic_ray.work_db import WorkDB, use_db
from cosmic_ray.work_item import TestOutcome, WorkerOutcome


def changed_lines(diff: str) -> tuple[str, str]:
    old = [ln[1:].strip() for ln in diff.splitlines() if ln.startswith("-") and not ln.startswith("---")]
    new = [ln[1:].strip() for ln in diff.splitlines() if ln.startswith("+") and not ln.startswith("+++")]
    return " / ".join(old), " / ".join(new)


def score(session: str) -> dict:
    with use_db(session, WorkDB.Mode.open) as db:
        items = {i.job_id: i for i in db.work_items}
        counts = {"mutants": len(items), "killed": 0, "incompetent": 0, "skipped": 0,
                  "survived": 0, "pending": 0}
        survivors = []
        done = set()
        for job_id, r in db.results:
            done.add(job_id)
            if r.worker_outcome == WorkerOutcome.SKIPPED:
                counts["skipped"] += 1
            elif r.test_outcome == TestOutcome.SURVIVED:
                counts["survived"] += 1
                m = items[job_id].mutations[0]
                old, new = changed_lines(r.diff or "")
                survivors.append({"line": m.start_pos[0], "operator": m.operator_name,
                                  "occurrence": m.occurrence, "old": old, "new": new})
            else:
                counts["killed"] += 1
                counts["incompetent"] += r.test_outcome == TestOutcome.INCOMPETENT
        counts["pending"] = len(items) - len(done)
    run = counts["killed"] + counts["survived"]
    counts["score"] = round(100.0 * counts["killed"] / run, 1) if run else None
    survivors.sort(key=lambda s: (s["line"], s["operator"], s["occurrence"]))
    return {**counts, "survivors": survivors}


def main(argv: list[str]) -> int:
    signal.signal(signal.SIGPIPE, signal.SIG_DFL)  # | head: stop quietly
    got = score(argv[0])
    if "--json" in argv:
        print(json.dumps(got, indent=1))
        return 0
    print(f"mutants {got['mutants']}, killed {got['killed']} (incompetent {got['incompetent']}), "
          f"survived {got['survived']}, skipped (annotations) {got['skipped']}, "
          f"pending {got['pending']}; score {got['score']} %")
    for s in got["survivors"]:
        print(f"  line {s['line']}: {s['operator']} #{s['occurrence']}: {s['old']}  ->  {s['new']}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
