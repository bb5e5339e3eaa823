#!/usr/bin/env bash
# The paper-scale reproduction, one resumable stage per call (details: experiments/reproduce.py).
#   bash experiments/reproduce.sh STAGE OUTDIR [--scale gpu|cpu] [--budget-s S] [--pack DIR]
# STAGE: train-bayes | train-bayes-authors | train-det | train-det-literal | train-all | eval | report | all | status
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
exec "${PYTHON:-python3}" "$here/reproduce.py" "$@"
