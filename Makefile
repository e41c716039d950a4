# Quick start: `make run` (install + train on the embedded defaults), `make test` (install + tests).
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip

.PHONY: install run demo test test-slow clean

$(VENV)/.installed: pyproject.toml ci/constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	$(PIP) install -q -c ci/constraints.txt -e ".[test]"
	touch $@

install: $(VENV)/.installed

run: install
	$(PY) lightning_jobs/train.py

demo: install
	$(PY) lightning_jobs/demo.py

# pytest exit code 5 (no tests collected) is a failure here, as is any other non-zero code.
test: install
	$(PY) -m pytest -q

# The slow tests include Ray training: the optional extra is installed for them.
test-slow: install
	$(PIP) install -q -c ci/constraints.txt -e ".[test,ray]"
	$(PY) -m pytest -q -m slow

clean:
	rm -rf $(VENV) outputs mlruns mlflow.db mlartifacts lightning_logs
