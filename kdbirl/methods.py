"""The one interface every IRL method implements, and the registry the
harness finds methods in.

A method is a class with a pydantic ``Settings`` model (every field has a
default; unknown keys are errors) and ``fit(problem, seed=..., show_progress=...)``
returning the shared :class:`~kdbirl.posterior.Posterior`. Methods register
under a name, either with :func:`register_method` or through the
``kdbirl.methods`` entry-point group in ``setup.cfg`` (how the baselines, and
a user's own method, plug in without ``kdbirl`` importing them by name).
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass
from importlib.metadata import entry_points
from typing import Any, ClassVar

import pydantic
from torch import Tensor

from kdbirl.demos import Agent, Demonstrations
from kdbirl.envs.mdp import TabularMDP
from kdbirl.posterior import Posterior
from kdbirl.rewards import RewardFamily


@dataclass(frozen=True)
class Problem:
    """What every method sees: the environment, the reward family and prior,
    and the expert's demonstrations. The true reward is not part of it."""

    model: TabularMDP
    family: RewardFamily
    expert: Demonstrations
    horizon: int
    """Trajectory length used to generate demonstrations."""
    agent: Agent = "optimal"
    """The agent model behind demonstrations (``optimal`` or ``boltzmann``)."""
    alpha: float = 1.0
    """Boltzmann confidence, when ``agent == "boltzmann"``."""
    training_pairs: int = 1000
    """KD-BIRL's training-set size ``m``."""
    training_rewards: int = 100
    """KD-BIRL's number of training rewards ``K``."""


class MethodSettings(pydantic.BaseModel):
    """Base of every method's settings: strict, unknown keys rejected.

    Every method names the same things the same way: ``num_chains``,
    ``num_samples`` (draws per chain after warm-up), ``warmup_steps``,
    ``prior_scale``. A subclass lists its former names in ``renamed``
    (old -> new); they are accepted, with a DeprecationWarning, for one release.
    """

    model_config = pydantic.ConfigDict(extra="forbid", frozen=True)
    renamed: ClassVar[dict[str, str]] = {}
    """Deprecated setting names of this method and what they are called now."""

    @pydantic.model_validator(mode="before")
    @classmethod
    def _accept_old_names(cls, data: Any) -> Any:
        return rename_deprecated(data, cls.renamed, cls.__name__)


def rename_deprecated(data: Any, renamed: dict[str, str], owner: str) -> Any:
    """Settings ``data`` with deprecated keys moved to their new names, warning once per key.

    Raises:
        ValueError: an old name and its new name are both given.
    """
    if not isinstance(data, dict) or not renamed:
        return data
    out = dict(data)
    for old, new in renamed.items():
        if old not in out:
            continue
        if new in out:
            raise ValueError(f"{old}: given together with its new name {new!r}, expected only {new!r}")
        warnings.warn(f"{owner}: setting {old!r} is deprecated and will be removed in the next release; "
                      f"use {new!r}", DeprecationWarning, stacklevel=2)
        out[new] = out.pop(old)
    return out


class Method:
    """Base class: subclasses set ``name`` and ``Settings`` and implement ``fit``."""

    name: ClassVar[str] = "method"
    Settings: ClassVar[type[MethodSettings]] = MethodSettings

    def __init__(self, settings: MethodSettings | dict[str, Any] | None = None) -> None:
        if settings is None:
            settings = {}
        if isinstance(settings, dict):
            settings = self.Settings(**settings)
        if not isinstance(settings, self.Settings):
            raise ValueError(f"settings: got {type(settings).__name__}, expected {self.Settings.__name__}")
        self.settings = settings

    def fit(self, problem: Problem, *, seed: int = 0, show_progress: bool = True) -> Posterior:
        """Infer a posterior over rewards from ``problem.expert``."""
        raise NotImplementedError


_REGISTRY: dict[str, type[Method]] = {}


def register_method(name: str, cls: type[Method]) -> None:
    """Make ``cls`` available to the harness and configs as ``name``."""
    _REGISTRY[name] = cls


def _entry_points() -> dict:
    return {ep.name: ep for ep in entry_points(group="kdbirl.methods")}


def available_methods() -> list[str]:
    """Names of the registered methods (entry points are listed, not imported)."""
    return sorted(set(_REGISTRY) | set(_entry_points()))


def get_method(name: str) -> type[Method]:
    """The method class registered as ``name`` (an entry point is imported on first use)."""
    if name not in _REGISTRY:
        eps = _entry_points()
        if name not in eps:
            raise ValueError(f"methods.{name}: unknown method, expected one of {available_methods()}")
        _REGISTRY[name] = eps[name].load()
    return _REGISTRY[name]


def reward_tensor_summary(reward: Tensor) -> list[float]:
    """A reward vector as a JSON-ready list."""
    return [float(v) for v in reward.reshape(-1)]
