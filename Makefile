# Two commands for a newcomer: `make report` (the main job) and `make test`.
# Each creates the virtual environment when it is missing.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
CONFIG ?= configs/default.yaml
OUT ?= runs/default

.PHONY: report test bench venv clean

$(VENV)/.installed: setup.cfg constraints.txt pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c constraints.txt torch==2.13.0
	$(PY) -m pip install -q -c constraints.txt -e '.[dev]'
	touch $@

venv: $(VENV)/.installed

report: venv
	$(PY) -m kdbirl.cli run $(CONFIG) --out $(OUT)
	$(PY) -m kdbirl.cli report $(OUT)

test: venv
	$(PY) -m pytest -q

clean:
	rm -rf $(VENV) runs
