#!/usr/bin/env bash
cd "$(dirname "$0")/../../../.."  # the repository root
while [ ! -f runs/q/done ]; do sleep 15; done
EV="--set eval.gaussian_sigmas=[0.0,0.5,1.0,2.0] --set eval.fgsm_epsilons=[] --set eval.dither=false"
.venv/bin/python -m bac eval-noise --config experiments/results/cpu-5seeds-envs8-anneal/config.toml --bayes runs/c5/train-bayes \
  --out runs/q/eval-propagate --quiet $EV --set eval.propagate_noise=true > runs/q/eval-propagate.log 2>&1
date >> runs/q/start.txt; touch runs/q/done2
