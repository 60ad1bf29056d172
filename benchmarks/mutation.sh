#!/usr/bin/env bash
# Mutation testing of small modules of tasks/ with cosmic-ray (pip install -e '.[mutation]').
#
#   benchmarks/mutation.sh [NAME ...]      NAME: a config in benchmarks/mutation/ (default: all)
#
# Slow (one test run per mutant) and not part of CI's run. cosmic-ray edits the module it
# mutates on disk, so each session runs in a scratch copy of the repository; the numba kernels
# run as Python (NUMBA_DISABLE_JIT=1). Reports (cr-report, and the score from cr-rate) go to
# $MUTATION_OUT (default: a temporary folder, printed at the end). docs/mutation.md holds the
# scores and the surviving mutants.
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
    rm -f "$db"
    nice -n 19 cosmic-ray init "$cfg" "$db"
    nice -n 19 cosmic-ray baseline "$cfg"
    nice -n 19 cosmic-ray exec "$cfg" "$db"
    cr-report "$db" --show-pending > "$out/$name.txt" || true
    echo "$name: $(cr-rate "$db" || true) % of mutants survived; report: $out/$name.txt"
done
echo "reports in $out"
