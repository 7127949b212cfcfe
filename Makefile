# Two commands for a newcomer: `make report` (the main job) and `make test`.
# Each creates the virtual environment when it is missing. `make report CONFIGS=FILE` runs and reports
# one config (written straight into $(OUT); several go to one subfolder each).
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
CONFIGS ?= $(wildcard configs/default/*.yaml)
OUT ?= runs/default
# two worker processes (results are identical on every executor; docs/scaling.md)
EXECUTOR ?= --executor process --workers 2
# the main job's calibration section: an SBC of default and paper KD-BIRL on the Figure 1 problem
# (only with the default configs; SBC_CONFIG=FILE runs another study into SBC_OUT)
ifeq ($(origin CONFIGS),file)
SBC_CONFIG ?= configs/sbc-default.yaml
endif
# 200: the acceptance protocol's (docs/calibration.md); at 100 the 20-bin chi-square has 5 expected per bin
SBC_SIMS ?= 200
SBC_OUT ?= $(OUT)/fig1-beta-neg

BENCH := scripts/bench_planning.py scripts/bench_likelihood.py scripts/bench_inference.py scripts/bench_avril.py scripts/bench_birl.py

.PHONY: report test test-fast bench venv clean

$(VENV)/.installed: setup.cfg constraints.txt pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q -c constraints.txt torch==2.13.0
	$(PY) -m pip install -q -c constraints.txt -e '.[dev,sepsis,ray,minari,sbi]'
	touch $@

venv: $(VENV)/.installed

report: venv
	$(PY) -m kdbirl.cli run $(CONFIGS) --out $(OUT) $(EXECUTOR)
	$(if $(SBC_CONFIG),$(PY) -m kdbirl.cli sbc $(SBC_CONFIG) --sims $(SBC_SIMS) --out $(SBC_OUT) $(EXECUTOR))
	$(PY) -m kdbirl.cli report $(if $(word 2,$(CONFIGS)),$(OUT)/*/results.json,$(OUT)) --out $(OUT)

test: venv
	$(PY) -m pytest -q

test-fast: venv
	$(PY) -m pytest -q -m "not slow"

bench: venv
	for b in $(BENCH); do echo "== $$b"; $(PY) $$b || exit 1; done

clean:
	rm -rf $(VENV) runs
