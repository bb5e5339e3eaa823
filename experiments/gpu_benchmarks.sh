#!/usr/bin/env bash
# All GPU measurements of one session in one call (the lent machine is scarce).
# Usage on a GPU machine (from the repo root):  bash experiments/gpu_benchmarks.sh OUTDIR [STAGES]
# STAGES: comma list of env,networks,mapping,train,eval (default: env,networks,mapping,train).
# Each stage has its own time cap so one slow stage cannot starve the rest; logs go to OUTDIR.
set -u
out=${1:?output directory}; stages=${2:-env,networks,mapping,train}
mkdir -p "$out"
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$out/card.txt"
python3 -c "import jax; print('jax', jax.__version__, jax.devices())" | tee -a "$out/card.txt"
stage() {  # stage NAME SECONDS CMD...
  local name=$1 secs=$2; shift 2
  [[ ",$stages," == *",$name,"* ]] || return 0
  echo "=== $name (cap ${secs}s) ==="
  local t0=$SECONDS
  timeout "$secs" "$@" 2>&1 | grep -v -i "warp" | tee "$out/$name.log"
  echo "=== $name done in $((SECONDS - t0))s ==="
}
stage env ${CAP_ENV:-150} python3 experiments/bench_env.py --world circuit2 --batches ${ENV_BATCHES:-1024,4096,16384} --steps ${ENV_STEPS:-50}
stage train ${CAP_TRAIN:-180} python3 experiments/bench_train.py --json "$out/train.json" ${TRAIN_ARGS:-}
stage networks ${CAP_NET:-150} python3 experiments/bench_networks.py ${NET_ARGS:-}
stage mapping ${CAP_MAP:-90} python3 experiments/bench_mapping.py --out "$out/mapping.json" ${MAP_ARGS:-}
stage eval ${CAP_EVAL:-300} python3 experiments/bench_eval.py --out "$out/eval"
