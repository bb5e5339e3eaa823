#!/usr/bin/env bash
# issue 24 measurements on the CPU, one after another (after the test suite ends)
cd "$(dirname "$0")/../../../.."  # the repository root
while pgrep -f "pytest -q -n 2" >/dev/null; do sleep 20; done
PY=.venv/bin/python
Q=runs/q
C5=experiments/results/cpu-5seeds-envs8-anneal/config.toml
EV="--set eval.gaussian_sigmas=[0.0,0.5,1.0,2.0] --set eval.fgsm_epsilons=[] --set eval.dither=false"
date > $Q/start.txt
# 1. propagated vs MC on a trained 5-seed Bayes agent (seed 1: the one that drives most)
for s in 0 1; do
  $PY experiments/check_uncertainty.py --run runs/c5/train-bayes/seed-$s --samples 500 --chunk 250 \
    --batch 64 --sigmas 0,0.5,1,2,4 --json $Q/check_c5_seed$s.json > $Q/check_c5_seed$s.txt 2>&1
done
date >> $Q/start.txt
# 2. a posterior that learns: default recipe of the 5-seed run + rho_learning_rate, 1 seed
$PY -m bac train --quiet --config experiments/default.toml --out $Q/train-rho \
  --set train.num_envs=8 --set agent.entropy_anneal=linear --set agent.rho_learning_rate=1e-2 \
  --set train.total_env_steps=51200 --set log.every_updates=20 --set log.mcap=false \
  --set train.checkpoint_every_updates=400 > $Q/train-rho.log 2>&1
date >> $Q/start.txt
# 3. propagate_noise on the 5-seed Bayes agents, same episodes as the committed answer
$PY -m bac eval-noise --config $C5 --bayes runs/c5/train-bayes --out $Q/eval-propagate --quiet $EV \
  --set eval.propagate_noise=true > $Q/eval-propagate.log 2>&1
date >> $Q/start.txt
# 4. the override sweep: off is the committed answer; on at two quantiles
for q in 0.9 0.5; do
  $PY -m bac eval-noise --config $C5 --bayes runs/c5/train-bayes --out $Q/eval-override-q$q --quiet \
    $EV --set eval.uncertainty_override=true --set eval.override_quantile=$q > $Q/eval-override-q$q.log 2>&1
  date >> $Q/start.txt
done
touch $Q/done
