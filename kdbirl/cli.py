"""Command line: ``kdbirl run CONFIG --out DIR`` and ``kdbirl report DIR [DIR...]``.

``kdbirl run`` takes ``--executor serial|process|ray``, ``--workers N`` and
``--ray-address ADDRESS`` (``kdbirl/executors``). Runs that fail are listed
one line each with their run id and error, and the command exits 1 (the
other runs are saved; a rerun redoes only the failed ones); Ctrl-C exits 130.

Invalid input (a config that does not validate, a missing results folder)
exits with code 2 and one line naming the key, the value and what was
expected, and writes nothing.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="kdbirl", description="Bayesian IRL experiments: KD-BIRL, AVRIL, BIRL.")
    sub = p.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run an experiment config and write DIR/results.json")
    run.add_argument("configs", nargs="+", type=Path, help="YAML experiment file(s)")
    run.add_argument("--out", type=Path, required=True,
                     help="output folder (with several configs: one subfolder per config name)")
    run.add_argument("--no-progress", action="store_true", help="turn progress bars off")
    _executor_args(run)
    rep = sub.add_parser("report", help="write report.md and figures from result folders")
    rep.add_argument("dirs", nargs="+", type=Path, help="folders holding results.json")
    rep.add_argument("--out", type=Path, default=None, help="report folder (default: the first DIR)")
    return p


def _executor_args(p: argparse.ArgumentParser) -> None:
    """``--executor``, ``--workers``, ``--ray-address`` (shared by the commands that run many tasks)."""
    p.add_argument("--executor", default="serial", help="serial (default) | process | ray: where the tasks run")
    p.add_argument("--workers", type=int, default=None,
                   help="worker processes or Ray CPUs (default: one per core; Ray cluster: its CPUs)")
    p.add_argument("--ray-address", default=None,
                   help="Ray only: default starts a local instance; 'auto' joins a running cluster; or HOST:PORT")


def _executor(args: argparse.Namespace):
    """The executor the arguments ask for (``ValueError`` on bad input)."""
    from kdbirl.executors import make_executor

    return make_executor(args.executor, args.workers, args.ray_address)


def _fail(message: str) -> int:
    print(f"kdbirl: error: {message}", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    from kdbirl.threads import use_single_thread

    use_single_thread()  # small tensors: one thread is faster, and see kdbirl.threads for MKL
    from kdbirl.config import load_config

    if args.command == "run":
        from kdbirl.harness import run_experiment

        try:  # validate everything before writing anything
            cfgs = [load_config(path) for path in args.configs]
        except ValueError as exc:
            return _fail(str(exc))
        from kdbirl.executors import TaskFailures

        try:
            executor = _executor(args)
        except ValueError as exc:
            return _fail(str(exc))
        try:
            with executor:
                for cfg in cfgs:
                    out = args.out if len(cfgs) == 1 else args.out / cfg.name
                    path = run_experiment(cfg, out, show_progress=False if args.no_progress else None,
                                          executor=executor)
                    print(f"wrote {path}")
        except TaskFailures as exc:
            for f in exc.failures:
                print(f"kdbirl: run {f.task_id} failed: {f.error}", file=sys.stderr)
            print(f"kdbirl: {len(exc.failures)} of {exc.total} runs failed; the others are saved, "
                  "run the same command again to redo only the failed ones", file=sys.stderr)
            return 1
        except KeyboardInterrupt:
            print("kdbirl: interrupted; finished runs are saved, run the same command again to go on",
                  file=sys.stderr)
            return 130
        return 0
    from kdbirl.harness import load_results

    try:
        results = [load_results(d) for d in args.dirs]
    except ValueError as exc:
        return _fail(str(exc))
    from kdbirl.report import write_report

    path = write_report(results, args.out or args.dirs[0])
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
