"""What NPE and NLE share: the optional-dependency check, local seeding, the simulation
budget that mirrors KD-BIRL's training set, and the problem checks.

Both methods run sbi (Boelts et al., 2025; https://sbi.readthedocs.io), a PyTorch library,
as its users do: a trainer (``NPE``, ``NLE``) with a density estimator, trained on
simulations of the project's own expert agents (:func:`kdbirl.demos.training_set`).
sbi is the optional extra ``kdbirl[sbi]``; this module imports it only when a method
is built, so the methods are listed, and their settings validate, without it.
"""
from __future__ import annotations

import contextlib
import importlib
import io
import warnings
from contextlib import contextmanager
from typing import Any, ClassVar, Iterator

import torch

from kdbirl.methods import Method, MethodSettings, Problem
from kdbirl.pipeline import KDBIRL

EXTRA = "kdbirl[sbi]"


def require_sbi(method: str) -> None:
    """Raise one ``ValueError`` naming the extra unless sbi can be imported."""
    try:
        importlib.import_module("sbi")
    except ImportError:
        raise ValueError(f"sbi: not installed, expected the optional dependency of method {method!r}; "
                         f"install it with pip install '{EXTRA}'") from None


@contextmanager
def seeded(seed: int) -> Iterator[None]:
    """Seed torch's global generator inside the block and restore it after.

    sbi draws network weights, the validation split, batches and posterior samples
    from torch's global generator and takes no ``generator`` argument, so the only way
    to make a fit a function of its seed without touching the caller's random state is
    to fork the generator around it.
    """
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        yield


def kdbirl_training_size(problem: Problem) -> tuple[int, int]:
    """``(K, m)``: KD-BIRL's training rewards and pairs on ``problem`` (the config's
    ``demos.training_rewards`` / ``training_pairs``, else its sizing rule)."""
    kd = KDBIRL(problem.model, problem.family, training_rewards=problem.training_rewards,
                training_pairs=problem.training_pairs, horizon=problem.horizon, agent=problem.agent,
                alpha=problem.alpha)
    return kd.training_rewards, kd.training_pairs


def check_tabular(problem: Problem, method: str) -> None:
    """Reject a control task: the simulator is the tabular model's agents."""
    if problem.simulator is not None and problem.expert.observations is not None:
        raise ValueError(f"simulator: got a control task with continuous observations, expected a tabular "
                         f"problem ({method} simulates the tabular model's agents, whose pairs carry no "
                         "continuous states)")


class SBIMethod(Method):
    """What NPE and NLE share: the extra is required when the method is built, and both refuse
    control tasks (their simulator is the tabular model's agents)."""

    amortised: ClassVar[bool] = True
    """What a fit trains does not depend on the expert's data (it is memoised by
    :mod:`kdbirl.reuse`): ``kdbirl sbc`` trains once in its own process and ships the result
    to its workers (``kdbirl/studies/sbc.py``)."""

    def __init__(self, settings: MethodSettings | dict[str, Any] | None = None) -> None:
        super().__init__(settings)
        require_sbi(self.name)

    def check(self, problem: Problem) -> None:
        check_tabular(problem, self.name)


@contextlib.contextmanager
def quiet(show_progress: bool):
    """Silence sbi's console lines (its convergence message is printed, not logged) unless progress is shown."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Data has constant values", category=UserWarning)
        if show_progress:
            yield
        else:
            with contextlib.redirect_stdout(io.StringIO()):
                yield


class NoTracker:
    """sbi's training logger, doing nothing (its default writes TensorBoard files under ``./sbi-logs``)."""

    log_dir = ""

    def log_metric(self, name: str, value: float, step: int | None = None) -> None:
        pass

    def log_metrics(self, metrics: dict[str, float], step: int | None = None) -> None:
        pass

    def log_params(self, params: dict[str, Any]) -> None:
        pass

    def add_figure(self, name: str, figure: Any, step: int | None = None) -> None:
        pass

    def flush(self) -> None:
        pass
