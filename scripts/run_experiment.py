"""Run experiment configs and write results.json (same as `kdbirl run`).

    .venv/bin/python scripts/run_experiment.py configs/default/fig1-beta-neg.yaml --out runs/fig1
"""
import sys

from kdbirl.cli import main

if __name__ == "__main__":
    sys.exit(main(["run", *sys.argv[1:]]))
