# Every target bootstraps .venv on a fresh machine; nothing else needs installing.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
CONFIG ?= experiments/default.toml
OUT    ?=
BAYES  ?=
DET    ?=
TRAIN_CONFIG ?=
EVAL_CONFIG  ?=
BENCH_CONFIG ?=
SET    ?=
PYTEST_ARGS ?=
WORKERS ?= 3

.PHONY: venv .venv test check lint bench-env bench-networks bench-train train demo eval-noise benchmark reproduce mutants clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e ".[dev,plot,render]"
	touch $(STAMP)

venv: $(STAMP)

# `make .venv` is the same as `make venv` (the folder name is what people type)
.venv: venv

# the whole suite, slow end-to-end tests included; the 25 slowest tests are listed at the end
test: $(STAMP)
	$(PY) -m pytest -q -n $(WORKERS) --dist loadgroup --durations=25 $(PYTEST_ARGS)

# quick: lint, then every test not marked slow or heavy
check: lint
	$(PY) -m pytest -q -n $(WORKERS) -m "not slow and not heavy" --durations=10 $(PYTEST_ARGS)

# mutation testing of the modules behind the verdict (about an hour on 2 cores; not in CI):
# MUTANTS= picks targets (tests/_mutants.py --help), e.g. MUTANTS="stats verdict" or "--issue"
mutants: $(STAMP)
	nice -n 10 $(PY) tests/_mutants.py $(MUTANTS)

lint: $(STAMP)
	$(PY) -m ruff check bac envs experiments tests

bench-env: $(STAMP)
	$(PY) experiments/bench_env.py

bench-networks: $(STAMP)
	$(PY) experiments/bench_networks.py

bench-train: $(STAMP)
	$(PY) experiments/bench_train.py

train: $(STAMP)
	$(PY) -m bac train --config $(CONFIG) $(if $(OUT),--out $(OUT),) $(foreach s,$(SET),--set $(s))

# a small training MCAP to open in Foxglove (docs/foxglove.md): 16 updates of default.toml in a
# new runs/demo-<time>/ (about a minute on 2 cores the first time, ~25 s with the compile cache)
demo: $(STAMP)
	$(PY) -m bac train --config $(CONFIG) --out $(or $(OUT),runs/demo-$(shell date +%Y%m%d-%H%M%S)) \
	  --set train.total_env_steps=2048 --set log.every_updates=4 $(foreach s,$(SET),--set $(s))

eval-noise: $(STAMP)
	$(PY) -m bac eval-noise $(if $(OUT),--out $(OUT),) $(if $(BAYES),--bayes $(BAYES),) \
	  $(if $(DET),--det $(DET),) $(if $(TRAIN_CONFIG),--train-config $(TRAIN_CONFIG),) \
	  $(if $(EVAL_CONFIG),--config $(EVAL_CONFIG),) $(foreach s,$(SET),--set $(s))

# uncertainty methods under depth-sensor corruptions: BAYES= and DET= are multi-seed run dirs
benchmark: $(STAMP)
	$(PY) -m bac benchmark $(if $(OUT),--out $(OUT),) $(if $(BAYES),--bayes $(BAYES),) \
	  $(if $(DET),--det $(DET),) $(if $(BENCH_CONFIG),--config $(BENCH_CONFIG),) \
	  $(foreach s,$(SET),--set $(s))

reproduce: $(STAMP)
	PYTHON=$(PY) bash experiments/reproduce.sh $(or $(STAGE),status) $(or $(OUT),runs/paper) $(if $(SCALE),--scale $(SCALE),)

clean:
	rm -rf $(VENV) .pytest_cache
