import sys
import bac.eval.cli as c
c.EVAL_UNCERTAINTY_OVERRIDE = sys.argv[1] == "on"
from bac.cli import main
sys.exit(main(["eval-noise", "--quiet", "--bayes", "runs/pilot-cpu-r3/train-bayes", "--det", "runs/pilot-cpu-r3/train-det",
  "--out", sys.argv[2], "--set", "eval.gaussian_sigmas=[0.0,0.5]", "--set", "eval.fgsm_epsilons=[]", "--set", "eval.levels_per_batch=2"]))
