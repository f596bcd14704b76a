# Two entry points (see README): `make demo` runs the closed-loop SITL demo, `make test` the tests.
# Both set themselves up: a virtual environment in .venv with the project installed.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-$(shell cat pyproject.toml | cksum | cut -d' ' -f1)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test]'
	touch $(STAMP)

.PHONY: setup demo test lint bench
setup: $(STAMP)

demo: $(STAMP)
	mkdir -p out
	$(BIN)/companion sim --scenario head-on --seed 1 --json --plot out/head-on.png

lint: $(STAMP)
	$(BIN)/ruff check companion avoidance sitl models tests bench

test: $(STAMP) lint
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	for b in bench/*.py; do echo "== $$b"; $(BIN)/python $$b; done
