#!/usr/bin/env bash
# Every GPU measurement of the throughput issue in one device call (the lent machine is scarce).
# Usage on a GPU machine (from the repo root):  bash experiments/gpu_benchmarks.sh OUTDIR [STAGES]
# Detached, so that polling calls cannot cut its later stages (each device call replaces the
# checkout): bash experiments/device_job.sh bench 560 'bash experiments/gpu_benchmarks.sh $JOB_OUT'
# STAGES: comma list of env,train,profile,networks,mapping,eval
#   (default env,train,profile,networks,mapping: at most 10 minutes on one H100 — the caps below
#   sum to 570 s, the ENV stage's 16,384 batch included; eval is extra).
# Each stage has its own time cap so one slow stage cannot starve the rest; each writes
# OUTDIR/<stage>.json (its numbers; train and networks rewrite it as they go, so a stage cut by
# its cap keeps what it measured) and OUTDIR/<stage>.log. Ratios are measured side by side in
# the same process: planar vs mjx sensors; Bayes vs DET and float32 vs bfloat16
# (agent.compute_dtype) in train; the conv fusions (agent.conv_fusion) x both dtypes in networks;
# mapping off / full / window.
set -u
out=${1:?output directory}; stages=${2:-env,train,profile,networks,mapping}
mkdir -p "$out"
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$out/card.txt"
python3 -c "import jax; print('jax', jax.__version__, jax.devices())" 2>&1 | grep -vi warp \
  | tee -a "$out/card.txt"
stage() {  # stage NAME SECONDS CMD...
  local name=$1 secs=$2; shift 2
  [[ ",$stages," == *",$name,"* ]] || return 0
  echo "=== $name (cap ${secs}s) ==="
  local t0=$SECONDS
  timeout "$secs" "$@" 2>&1 | grep -v -i "warp" | tee "$out/$name.log"
  echo "=== $name done in $((SECONDS - t0))s ==="
}
stage env ${CAP_ENV:-150} python3 experiments/bench_env.py --world circuit2 \
  --batches ${ENV_BATCHES:-4096,16384} --steps ${ENV_STEPS:-50} --json "$out/env.json"
# Bayes float32, Bayes bfloat16, DET float32, DET bfloat16 (in that order: the Bayes pair
# first), each compiled once (~1 min for Bayes), then 2 timed chunks of 5 updates, taken in turn.
stage train ${CAP_TRAIN:-190} python3 experiments/bench_train.py --json "$out/train.json" \
  --compute-dtypes float32,bfloat16 --updates 5 --repeats 2 ${TRAIN_ARGS:-}
stage profile ${CAP_PROFILE:-120} python3 experiments/profile_train.py --num-envs 4096 \
  --json "$out/profile.json" --trace /tmp/bac-trace ${PROFILE_ARGS:-}
# B = 4096 (one rollout step) and 16384 (one update microbatch of paper_bayes.toml); DET and the
# three Bayes conv fusions, each in float32 and bfloat16.
stage networks ${CAP_NET:-70} python3 experiments/bench_networks.py --no-fullcov \
  --compute-dtypes float32,bfloat16 --fusions none,grouped,block \
  --sizes ${NET_SIZES:-4096,16384} --reps 10 --json "$out/networks.json" ${NET_ARGS:-}
stage mapping ${CAP_MAP:-40} python3 experiments/bench_mapping.py --num-envs 4096 \
  --out "$out/mapping.json" ${MAP_ARGS:-}
stage eval ${CAP_EVAL:-300} python3 experiments/bench_eval.py --out "$out/eval"
exit 0
