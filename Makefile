# Two commands matter: `make study` (the whole pipeline) and `make test` (the test suite).
# Each creates .venv and installs the exact pins of constraints.txt on first use.
PY      ?= python3
# Where torch comes from. Empty: pip's own indexes (PyPI's torch 2.13.0 is a CUDA build of several GB on Linux).
# On a machine without a GPU: make venv TORCH_INDEX=https://download.pytorch.org/whl/cpu
TORCH_INDEX ?=
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed

.PHONY: venv test test-fast lint study sensitivity tuning smoke bench cartpole clean

venv: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -c constraints.txt $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX)) torch==2.13.0
	$(BIN)/pip install --quiet -c constraints.txt -e '.[dev]'
	$(BIN)/rerun analytics disable >/dev/null 2>&1 || true
	touch $(STAMP)

# The README's test command: lint, then every test including the slow ones (the smoke pipeline, the train
# notebook with two workers, `aqrr bench --quick --json`, the Ray tests of `aqrr sweep`).
test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -m "slow or not slow" -q

# Everything but the slow tests, for the edit-test loop.
test-fast: $(STAMP)
	$(BIN)/python -m pytest -m "not slow" -q

lint: $(STAMP)
	$(BIN)/ruff check . && $(BIN)/ruff format --check .

# `aqrr sweep` starts a local Ray, which binds to the machine's network address; NETNS runs the stages in a
# loopback-only network namespace (needs root). `make study NETNS=` (or tuning, sensitivity) runs without one.
NETNS ?= unshare -n sh -c 'ip link set lo up; exec "$$0" "$$@"'

# The full study at paper scale: dvc repro of the report stage and every stage it depends on: the train
# stages, and the tuning study, whose finding the report's first section quotes.
study: $(STAMP)
	PATH=$(abspath $(BIN)):$$PATH $(NETNS) $(BIN)/dvc repro report

# The sensitivity study (reports/sensitivity.md): its sweep stages, then its report.
sensitivity: $(STAMP)
	PATH=$(abspath $(BIN)):$$PATH $(NETNS) $(BIN)/dvc repro sensitivity

# The tuning study (reports/tuning.md): the tuning sweep, the choice, the judging sweep, then its report.
tuning: $(STAMP)
	PATH=$(abspath $(BIN)):$$PATH $(NETNS) $(BIN)/dvc repro tuning

# Every stage end to end at smoke size in a temporary copy (outputs kept under $$SMOKE_DIR when set).
smoke: $(STAMP)
	PATH=$(abspath $(BIN)):$$PATH $(BIN)/python -m aqrr.commands.smoke

# One torch thread per process, as every recorded run (docs/bench-runs.csv): the cores check needs fewer
# threads per process than the workers use together.
bench: $(STAMP)
	$(BIN)/aqrr --threads 1 bench

# ddqn solving CartPole-v1 at the budget of docs/learner.md: minutes, so a command rather than a test.
cartpole: $(STAMP)
	$(BIN)/aqrr cartpole

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
