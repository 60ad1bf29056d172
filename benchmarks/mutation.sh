#!/usr/bin/env bash
# Mutation testing of small modules of tasks/ with cosmic-ray (pip install -e '.[mutation]').
#
#   benchmarks/mutation.sh [NAME ...]      NAME: a config in benchmarks/mutation/ (default: all)
#   MUTATION_RETRY=1 MUTATION_OUT=DIR benchmarks/mutation.sh NAME
#       runs only the surviving mutants of the session in DIR again (after tests were added;
#       the module must be unchanged since the session began)
#
# Slow (one test run per mutant) and not part of CI's run. cosmic-ray edits the module it
# mutates on disk, so each session runs in a scratch copy of the repository; the numba kernels
# run as Python (NUMBA_DISABLE_JIT=1). Reports (cr-report, and the score from cr-rate) go to
# $MUTATION_OUT (default: a temporary folder, printed at the end): per session the cosmic-ray
# database, cr-report's report and NAME.score.txt (benchmarks/mutation/score.py: killed,
# survived, skipped, the score and one line per surviving mutant). Mutants inside type
# annotations (never evaluated: from __future__ import annotations) are skipped, not run
# (benchmarks/mutation/skip_annotations.py). docs/mutation.md holds the scores and the
# surviving mutants.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
out=${MUTATION_OUT:-$(mktemp -d -t furnace-mutation-XXXXXX)}
mkdir -p "$out"
names=("$@")
if [ ${#names[@]} -eq 0 ]; then
    for cfg in "$root"/benchmarks/mutation/*.toml; do names+=("$(basename "$cfg" .toml)"); done
fi
work=$(mktemp -d -t furnace-mutation-work-XXXXXX)
trap 'rm -rf "$work"' EXIT
# a copy of the code and tests, importable as furnace_wall.* (the layout of .dev/ in a checkout)
cp -r "$root/tasks" "$root/storage" "$root/pipeline" "$root/tests" "$root/pyproject.toml" "$work/"
find "$work" -name __pycache__ -prune -exec rm -rf {} +
mkdir -p "$work/.dev/furnace_wall"
for d in tasks storage pipeline; do ln -s "$work/$d" "$work/.dev/furnace_wall/$d"; done
export PYTHONPATH="$work/.dev" NUMBA_DISABLE_JIT=1 FURNACE_NO_PROGRESS=1
cd "$work"
for name in "${names[@]}"; do
    cfg="$root/benchmarks/mutation/$name.toml"
    db="$out/$name.sqlite"
    if [ -n "${MUTATION_RETRY:-}" ]; then
        MODULE_ROOT="$root" python "$root/benchmarks/mutation/retry_survivors.py" "$db"
        python "$root/benchmarks/mutation/skip_annotations.py" "$db"
    else
        rm -f "$db"
        nice -n 19 cosmic-ray init "$cfg" "$db"
        python "$root/benchmarks/mutation/skip_annotations.py" "$db"
    fi
    nice -n 19 cosmic-ray baseline "$cfg"
    nice -n 19 cosmic-ray exec "$cfg" "$db"
    cr-report "$db" --show-pending > "$out/$name.txt" || true
    python "$root/benchmarks/mutation/score.py" "$db" > "$out/$name.score.txt"
    echo "$name: $(head -1 "$out/$name.score.txt"); report: $out/$name.txt"
done
echo "reports in $out"
