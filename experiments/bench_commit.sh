#!/usr/bin/env bash
# An older commit against the working tree, side by side: bench_xla_flags.py's measurements
# (default.toml; trainer init + chunk compile, eval sweep compile, env-steps/s; persistent cache
# off, bac's default XLA flags) in one process per (tree, kind), alternating the order between
# rounds so a load change touches both alike. One JSON line per process on stdout.
#   bash experiments/bench_commit.sh BASE_COMMIT [ROUNDS] > out.jsonl
set -euo pipefail
base=${1:?base commit}; rounds=${2:-2}
repo=$(cd "$(dirname "$0")/.." && pwd)
py=${PY:-$repo/.venv/bin/python}
tree=$(mktemp -d)/base
git -C "$repo" worktree add -f --detach "$tree" "$base" -q
trap 'git -C "$repo" worktree remove --force "$tree"' EXIT
export JAX_PLATFORMS=cpu
for round in $(seq 1 "$rounds"); do
  for kind in bayes det; do
    order="base head"; [ $((round % 2)) -eq 0 ] && order="head base"
    for which in $order; do
      dir=$repo; [ "$which" = base ] && dir=$tree
      (cd "$dir" && PYTHONPATH=$dir "$py" experiments/bench_xla_flags.py --child "$kind" \
         --updates 4 --repeats 3 2>/dev/null | tail -1 | "$py" -c "
import json, sys
d = json.load(sys.stdin); d.pop('first_chunk_metrics')
print(json.dumps({'round': $round, 'tree': '$which', 'commit': '$( [ "$which" = base ] && echo "$base" || git -C "$repo" rev-parse --short HEAD)', 'kind': '$kind', **d}))")
    done
  done
done
