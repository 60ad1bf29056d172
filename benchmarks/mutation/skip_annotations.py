"""Mark the mutants inside type annotations of a cosmic-ray session as skipped (before exec).

    python benchmarks/mutation/skip_annotations.py SESSION.sqlite

Every module mutated here starts with ``from __future__ import annotations``: its annotations
are strings that nothing evaluates, so a mutant there (``int | None`` -> ``int * None``) cannot
change what the code does and no test can kill it. They are skipped, not run; ``score.py``
counts them apart (never as killed). A module without that import is left alone.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

from cosmic_ray.work_db import WorkDB, use_db
from cosmic_ray.work_item import WorkerOutcome, WorkResult


def annotation_spans(source: str) -> list[tuple[tuple[int, int], tuple[int, int]]]:
    """((line, col), (end line, end col)) of every annotation (1-based lines, 0-based columns),
    or none when the module's annotations are evaluated."""
    tree = ast.parse(source)
    future = any(isinstance(n, ast.ImportFrom) and n.module == "__future__"
                 and any(a.name == "annotations" for a in n.names) for n in tree.body)
    if not future:
        return []
    spans = []
    for node in ast.walk(tree):
        anns = []
        if isinstance(node, ast.arg):
            anns.append(node.annotation)
        elif isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            anns.append(node.returns)
        elif isinstance(node, ast.AnnAssign):
            anns.append(node.annotation)
        spans += [((a.lineno, a.col_offset), (a.end_lineno, a.end_col_offset))
                  for a in anns if a is not None]
    return spans


def main(session: str) -> int:
    skipped = 0
    spans: dict[Path, list] = {}
    with use_db(session, WorkDB.Mode.open) as db:
        for item in db.pending_work_items:
            inside = True
            for m in item.mutations:
                path = Path(m.module_path)
                if path not in spans:
                    spans[path] = annotation_spans(path.read_text())
                start, end = tuple(m.start_pos), tuple(m.end_pos)
                inside &= any(s <= start and end <= e for s, e in spans[path])
            if inside and item.mutations:
                db.set_result(item.job_id, WorkResult(
                    worker_outcome=WorkerOutcome.SKIPPED,
                    output="in a type annotation (not evaluated)"))
                skipped += 1
    print(f"{session}: {skipped} mutants in annotations skipped")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
