# hjb_jax: the two set-up commands are `make demo` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install test test-slow demo lint bench reproduce clean compare compare-quick

install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

test: install
	$(BIN)/python -m pytest

test-slow: install
	$(BIN)/python -m pytest -m slow

demo: install
	$(BIN)/python experiments/demo.py

lint: install
	$(BIN)/ruff check hjb_jax tests experiments

bench: install
	$(BIN)/python experiments/bench.py

# HJB-GP / HJB-MLP / brax PPO side by side, plus the street crossing (experiments/out/compare/)
compare: install
	$(BIN)/python experiments/compare_ppo.py

compare-quick: install
	$(BIN)/python experiments/compare_ppo.py --quick

clean:
	rm -rf $(VENV) outputs multirun demo_out
