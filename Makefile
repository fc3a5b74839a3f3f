# Two entry points (see README): `make run` starts the lab, `make test` runs every test.
# Both create .venv/ at the repo root on first use.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python

.PHONY: run test bench clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	touch $@

run: $(VENV)/.installed
	bash scripts/install_gl.sh
	$(PY) -m app

test: $(VENV)/.installed
	bash scripts/install_chromium.sh
	bash scripts/install_gl.sh
	$(PY) -m pytest -q

bench: $(VENV)/.installed
	$(PY) benchmarks/bench_core.py
	$(PY) benchmarks/bench_app.py --quick
	$(PY) benchmarks/render.py --quick

clean:
	rm -rf $(VENV) build *.egg-info
