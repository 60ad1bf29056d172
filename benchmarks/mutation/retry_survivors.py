"""Make a session's surviving mutants pending again, so that ``cosmic-ray exec`` runs only them
(with the tests as they are now: after a test was added to kill them).

    python benchmarks/mutation/retry_survivors.py SESSION.sqlite

Only for a session whose module is unchanged since ``cosmic-ray init`` (the mutants are
positions in it): the script refuses a session where a survivor's line no longer reads as its
diff says, which it checks against MODULE_ROOT (default: the working directory).
"""

from __future__ import annotations

import os
import sqlite3
import sys
from pathlib import Path


def main(session: str) -> int:
    root = Path(os.environ.get("MODULE_ROOT", "."))
    con = sqlite3.connect(session)
    rows = con.execute(
        "SELECT r.job_id, m.module_path, m.start_pos_row, r.diff FROM work_results r "
        "JOIN mutation_specs m ON m.job_id = r.job_id WHERE r.test_outcome = 'SURVIVED'").fetchall()
    for _, module, row, diff in rows:
        old = [ln[1:] for ln in (diff or "").splitlines()
               if ln.startswith("-") and not ln.startswith("---")]
        lines = (root / module).read_text().splitlines()
        if old and old[0].rstrip() not in (ln.rstrip() for ln in lines[max(0, row - 3):row + 3]):
            print(f"{session}: {module} changed since the session began (line {row}); "
                  "run the whole session again", file=sys.stderr)
            return 1
    con.executemany("DELETE FROM work_results WHERE job_id = ?", [(r[0],) for r in rows])
    con.commit()
    print(f"{session}: {len(rows)} surviving mutants to run again")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
