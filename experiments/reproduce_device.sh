#!/usr/bin/env bash
# One device call of the paper reproduction: the whole pipeline runs detached on the lent
# machine (so it survives the end of this call), and this call polls it, packing what must
# come back into $OUT. Run it again in the next call (within the machine's idle window) to keep
# polling; it never starts a second pipeline while one is running.
#   bash experiments/reproduce_device.sh OUTDIR POLL_SECONDS [SCALE]   (SCALE: gpu | gpu-short)
set -u
out=${1:?output directory}; poll=${2:-540}; scale=${3:-gpu}
if [ ! -d /tmp/site/mujoco ]; then
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --find-links .whl \
    --target /tmp/site mujoco==4.0.1 mujoco-core==4.0.1 mujoco-mjx==3.17.0 trimesh glfw \
    pyopengl mcap zstandard 2>&1 | grep -v WARN | tail -2
fi
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
mkdir -p "$out"
pidf="$out/pipeline.pid"
if ! { [ -f "$pidf" ] && kill -0 "$(cat "$pidf")" 2>/dev/null; }; then
  if [ ! -f "$out/pipeline.done" ]; then
    setsid nohup bash -c "
      bash experiments/reproduce.sh train-all '$out' --scale $scale --budget-s 1500
      bash experiments/reproduce.sh eval '$out' --scale $scale --budget-s 1200
      bash experiments/reproduce.sh report '$out' --scale $scale
      touch '$out/pipeline.done'" > "$out/pipeline.log" 2>&1 < /dev/null &
    echo $! > "$pidf"
    echo "pipeline started: pid $(cat "$pidf")"
  fi
fi
t0=$SECONDS
while [ $((SECONDS - t0)) -lt "$poll" ] && [ ! -f "$out/pipeline.done" ]; do
  sleep 20
  printf '%s ' "$((SECONDS - t0))s"; nvidia-smi --query-gpu=utilization.gpu,memory.used \
    --format=csv,noheader 2>/dev/null | tr '\n' ' '
  for s in train-bayes train-bayes-authors train-det train-det-literal; do
    tail -n 1 "$out/$s/metrics.csv" 2>/dev/null | cut -d, -f1,4 | tr '\n' ' '
  done; echo
done
tail -n 5 "$out"/*.log 2>/dev/null | grep -v -i warp
if [ -n "${OUT:-}" ]; then
  for s in train-bayes train-bayes-authors train-det train-det-literal eval report; do
    python3 -c "
import sys; from pathlib import Path; sys.path.insert(0, 'experiments')
import reproduce; reproduce.pack(Path('$out').resolve(), '$s', Path('$OUT'))" 2>&1 | tail -1
  done
  cp "$out"/*.log "$out"/progress.json "$out"/card.txt "$OUT"/ 2>/dev/null
fi
[ -f "$out/pipeline.done" ] && echo "PIPELINE DONE" || echo "pipeline still running"
