"""Write report.md and its figures from result folders (same as `kdbirl report`).

    .venv/bin/python scripts/make_report.py runs/fig1 [runs/other ...] [--out DIR]
"""
import sys

from kdbirl.cli import main

if __name__ == "__main__":
    sys.exit(main(["report", *sys.argv[1:]]))
