# hjb_jax: the two set-up commands are `make demo` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install test test-slow wheel-test test-launcher demo lint bench bench-readme bench-quick bench-batch reproduce \
	fuzz compare compare-quick clean

install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

# Two pytest workers: the suite is bound by single-threaded XLA compiles and subprocess start-ups,
# so both cores pay off (measured on this 2-core CPU: 7 min 15 s against about 11 min serially).
# The 15 slowest tests are listed at the end, so a CI log shows where the budget goes.
test: install
	$(BIN)/python -m pytest -n 2 --durations=15

test-slow: install
	$(BIN)/python -m pytest -m slow

# The wheel outside the checkout: python -m build, a fresh venv, the three CLIs from an empty
# directory (also part of make test; about 40 s)
wheel-test: install
	$(BIN)/python -m pytest tests/test_packaging.py

# hjb-train --multirun through hydra-submitit-launcher (submitit_local), the cluster extra
test-launcher: install
	$(BIN)/python -m pip install --quiet -e '.[dev,cluster]'
	$(BIN)/python -m pytest -m slow tests/test_launcher.py

demo: install
	$(BIN)/python experiments/demo.py

lint: install
	$(BIN)/ruff check hjb_jax tests experiments

# writes experiments/out/bench.md and bench.json only; make bench-readme copies the table into README.md
bench: install
	$(BIN)/python experiments/bench.py

bench-readme: install
	$(BIN)/python experiments/bench.py --update-readme

bench-quick: install
	$(BIN)/python experiments/bench.py --quick

bench-batch: install
	$(BIN)/python experiments/bench_batch.py --model gp --B 8

reproduce: install
	$(BIN)/python experiments/reproduce.py

fuzz: install
	$(BIN)/python experiments/fuzz.py --n 1000

# HJB-GP / HJB-MLP / brax PPO side by side, plus the street crossing (experiments/out/compare/)
compare: install
	$(BIN)/python experiments/compare_ppo.py

compare-quick: install
	$(BIN)/python experiments/compare_ppo.py --quick

clean:
	rm -rf $(VENV) outputs multirun demo_out
