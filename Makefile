# Two entry points, each creating .venv on first use:
#   make serve   start the app on the shipped sample beat at http://127.0.0.1:8080
#   make test    install the test extras and run ruff plus the whole test suite
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: serve test test-fast bench bench-app clean

$(BIN)/activate:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

$(VENV)/.installed: pyproject.toml | $(BIN)/activate
	$(BIN)/pip install -q -e .
	touch $@

$(VENV)/.installed-test: pyproject.toml | $(BIN)/activate
	$(BIN)/pip install -q -e '.[test]'
	touch $(VENV)/.installed $@

serve: $(VENV)/.installed
	$(BIN)/cilia serve

test: $(VENV)/.installed-test
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q -n auto --dist loadfile

$(VENV)/.installed-bench: pyproject.toml | $(BIN)/activate
	$(BIN)/pip install -q -e '.[test,bench]'
	touch $(VENV)/.installed $(VENV)/.installed-test $@

bench: $(VENV)/.installed-bench
	$(BIN)/python benchmarks/bench_fit.py

bench-app: $(VENV)/.installed-test
	$(BIN)/python benchmarks/bench_app_load.py

test-fast: $(VENV)/.installed-test
	$(BIN)/python -m pytest -q -m "not e2e"

clean:
	rm -rf $(VENV) build *.egg-info
