"""Experiment configuration: a strict YAML schema (pydantic; unknown keys are
errors). The schema is documented in ``configs/README.md``.

Method settings are validated by each method's own ``Settings`` model, found
through the method registry, so a user's method validates the same way.
A methods key is a registered method name, optionally with a label after
``@`` (``kdbirl@grid``) so one method can appear with several settings.
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Any, Literal

import pydantic
import yaml
from pydantic import (
    BaseModel, ConfigDict, Field, PositiveFloat, PositiveInt, StrictFloat, StrictInt, model_validator,
)

from kdbirl.envs.registry import get_env
from kdbirl.methods import MethodSettings, get_method
from kdbirl.rewards import FeatureSpec, feature_kinds


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)  # .inf / .nan: no number we take


class EnvConfig(BaseModel):
    """``name`` (a registered environment, default ``gridworld``) and that
    environment's own settings, validated by its ``Settings`` model
    (:mod:`kdbirl.envs.registry`) and stored with their defaults filled in, so
    ``cfg.env.size`` reads as before on Gridworld."""

    model_config = ConfigDict(extra="allow", frozen=True)
    name: str = "gridworld"

    @model_validator(mode="before")
    @classmethod
    def _by_environment(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            return data
        data = dict(data)
        name = data.pop("name", "gridworld")
        try:
            settings = get_env(str(name)).Settings.model_validate(data)  # (not **data: keys may not be text)
        except pydantic.ValidationError as exc:
            raise ValueError(str(ConfigError.from_pydantic(exc, prefix="env"))) from None
        return {"name": name, **settings.model_dump()}

    def settings(self) -> dict[str, Any]:
        """The environment's settings (everything but ``name``)."""
        return dict(self.__pydantic_extra__ or {})


class PriorConfig(_Strict):
    low: float | list[float] | None = None
    high: float | list[float] | None = None


class FeaturesConfig(_Strict):
    """``reward.features``: which feature matrix the ``features`` family uses.

    ``kind`` is a registered feature kind (:func:`kdbirl.rewards.feature_kinds`:
    ``coords``, ``rbf``, and any an environment registers), or ``null`` for the
    environment's default features. ``rbf`` needs ``count`` and ``width``.
    """

    kind: str | None = None
    count: int | None = Field(None, ge=1)
    """``D``, the number of features (``rbf``: bumps on a regular lattice)."""
    width: float | None = Field(None, gt=0.0)
    """``rbf``: the bumps' standard deviation, in units of the unit square."""

    @model_validator(mode="after")
    def _kind_settings(self) -> FeaturesConfig:
        if self.kind == "rbf":
            for key in ("count", "width"):
                if getattr(self, key) is None:
                    raise ValueError(f"reward.features.{key}: got None, expected a value for kind 'rbf'")
        if self.kind in (None, "coords") and (self.count is not None or self.width is not None):
            key = "count" if self.count is not None else "width"
            raise ValueError(f"reward.features.{key}: got {getattr(self, key)}, expected no {key} for kind "
                             f"{self.kind!r} (its features are fixed)")
        if self.kind is not None and self.kind not in feature_kinds():
            raise ValueError(f"reward.features.kind: got {self.kind!r}, expected one of {list(feature_kinds())} "
                             f"or null (the environment's features)")
        return self

    def spec(self) -> FeatureSpec:
        return FeatureSpec(self.kind, self.count, self.width)

    def known_dim(self) -> int | None:
        """``D`` where the config alone fixes it (``rbf``: ``count``; ``coords``: 2 on a grid)."""
        return self.count if self.kind == "rbf" else 2 if self.kind == "coords" else None


class RewardConfig(_Strict):
    family: Literal["linear", "nonparametric", "features"] = "linear"
    true: list[float] | Literal["sample"] | None = None
    """Linear: ``beta``; features: ``w`` (one weight per feature); nonparametric:
    one value per state (``s = x * size + y``); ``sample``: drawn from the
    family's prior with the run's seed. Omitted (with no ``target``) only when
    the expert is not simulated (``demos.file``, ``demos.minari`` or ``demos.expert``): there is
    then no true reward."""
    target: tuple[int, int] | None = None
    """Nonparametric only: reward 1 at cell ``(x, y)``, 0 elsewhere."""
    features: FeaturesConfig | None = None
    """Family ``features`` only; ``None``: the environment's default features."""
    prior: PriorConfig | None = None

    @model_validator(mode="after")
    def _one_truth(self) -> RewardConfig:
        if self.true is not None and self.target is not None:
            raise ValueError(f"reward.true: got {self.true}, expected exactly one of 'true' and 'target'")
        if self.target is not None and self.family != "nonparametric":
            raise ValueError(f"reward.target: got {list(self.target)}, expected 'true' for the {self.family} family")
        if self.features is not None and self.family != "features":
            raise ValueError(f"reward.features: got {self.features.model_dump()}, expected it only with "
                             f"family 'features' (got family {self.family!r})")
        if self.family == "features" and isinstance(self.true, list):
            dim = (self.features or FeaturesConfig()).known_dim()
            if dim is not None and len(self.true) != dim:
                raise ValueError(f"reward.true: got {len(self.true)} values, expected {dim} (one per feature)")
        return self

    def feature_spec(self) -> FeatureSpec | None:
        """The :class:`~kdbirl.rewards.FeatureSpec` of a ``features`` family, else ``None``."""
        if self.family != "features":
            return None
        return (self.features or FeaturesConfig()).spec()


class DemosConfig(_Strict):
    expert_pairs: PositiveInt = 30
    agent: Literal["optimal", "boltzmann"] = "optimal"
    alpha: float = Field(1.0, gt=0.0)
    training_pairs: PositiveInt | Literal["auto"] = "auto"
    """KD-BIRL's ``m``; ``auto``: its sizing rule (:func:`kdbirl.pipeline.training_set_size`)."""
    training_rewards: PositiveInt | Literal["auto"] = "auto"
    """KD-BIRL's ``K``; ``auto``: its sizing rule (the paper's 1000 and 100 on its own problems)."""
    file: str | None = None
    """Logged expert demonstrations (``.npz`` or ``.csv``, :mod:`kdbirl.demos_io`) instead of simulated ones."""
    minari: str | None = Field(None, min_length=1)
    """A locally stored Minari dataset id (``namespace/name-vN``, :func:`kdbirl.demos_io.load_minari`,
    extra ``kdbirl[minari]``) as logged expert demonstrations."""
    expert: str | None = None
    """A behaviour policy the environment ships (``clinicians`` on ICU-Sepsis) as the expert;
    ``None``: the ``agent`` for the true reward."""
    expert_trajectories: PositiveInt | None = None
    """The simulated expert gives this many whole trajectories (every pair before each
    episode ends) instead of ``expert_pairs`` pairs (AVRIL's protocol counts trajectories)."""

    @property
    def logged(self) -> bool:
        """Whether the expert's pairs are logged data (``file`` or ``minari``)."""
        return self.file is not None or self.minari is not None

    @model_validator(mode="after")
    def _one_source(self) -> DemosConfig:
        given = [k for k in ("file", "minari", "expert") if getattr(self, k) is not None]
        if len(given) > 1:
            raise ValueError(f"demos.{given[1]}: got {getattr(self, given[1])!r}, expected one expert source "
                             f"(not both {given[0]!r} and {given[1]!r})")
        if self.expert_trajectories is not None and given:
            raise ValueError(f"demos.expert_trajectories: got {self.expert_trajectories}, expected it only "
                             f"with a simulated expert (no {given[0]!r})")
        if self.file is not None and not Path(self.file).is_file():
            raise ValueError(f"demos.file: got {self.file!r}, expected an existing .npz or .csv file")
        return self


class MetricsConfig(_Strict):
    posterior_evd_samples: PositiveInt = 1000
    """Posterior samples the posterior EVD averages over (a deterministic systematic
    subsample; each is one MDP solve, so at large S this sets the metrics' cost)."""
    posterior_evd_rel_se: PositiveFloat | None = None
    """Stop the posterior EVD once its Monte Carlo standard error is at most this times its
    value (samples taken 16 at a time, spread over the subsample; results then also record
    ``evd_posterior_se`` and ``evd_posterior_samples``); ``None``: every subsample sample."""
    reference: Literal["none", "exact"] = "none"
    """``exact``: also compute the exact posterior of the expert model (:mod:`kdbirl.metrics.reference`;
    a known tabular agent model): on a grid over the prior box for at most 3 reward parameters, by
    random-walk Metropolis chains started at the truth beyond that; and record each method's W1
    distance to it and the exact posterior's own metrics (``results.json``: ``reference`` per run,
    ``w1_exact_params`` / ``w1_exact_rewards`` / ``nevd_minus_exact`` per method)."""
    reference_resolution: int = Field(101, ge=2)
    """Grid points per parameter of the exact reference (at most 3 parameters)."""
    reference_chains: int = Field(64, ge=2)
    """Chains of the sampled exact reference (more than 3 parameters)."""
    reference_draws: int = Field(400, ge=4)
    """Draws per chain of the sampled exact reference, after as many warm-up steps."""


class DecisionsConfig(_Strict):
    """``decisions:``: what the harness decides with each method's posterior
    (:mod:`kdbirl.decisions`; recorded per method and run, ``configs/README.md``).

    Absent, nothing is decided (and the config hashes as before the block existed).
    """

    alpha: float = Field(0.95, gt=0.0, le=1.0)
    """CVaR level: the robust objective's CVaR is the mean of the lowest ``1 - alpha`` share of returns."""
    lam: float | list[float] = 0.0
    """BROIL's weight on the expected return (``1 - lam`` on the CVaR), in [0, 1]; a list gives a
    risk-return frontier (one robust policy per value)."""
    delta: float = Field(0.05, gt=0.0, lt=1.0)
    """The posterior-mean policy's loss bound holds with probability ``1 - delta``."""
    baseline: Literal["expert", "uniform", "none"] = "none"
    """Regret against this policy instead of the plain return: ``expert`` is the environment's
    shipped behaviour policy (``demos.expert``, e.g. the clinicians) or else the demonstrations'
    empirical policy; ``uniform`` the uniform policy over admissible actions."""
    query_rounds: int = Field(0, ge=0)
    """Rounds of active demonstration queries after the initial demonstrations (0: none)."""
    query_k: int = Field(1, ge=1)
    """States queried per round."""
    query_criterion: Literal["action_entropy", "value_of_information"] = "action_entropy"
    """How :func:`kdbirl.decisions.query_states` ranks states."""
    samples: PositiveInt = 1000
    """Posterior samples the LP and the bound use at most (chains thinned evenly, weighted posteriors
    resampled systematically: :func:`kdbirl.decision_runs.decision_samples`)."""

    @model_validator(mode="after")
    def _lams(self) -> DecisionsConfig:
        lams = self.lams
        if not lams:
            raise ValueError("decisions.lam: got [], expected a number or a non-empty list in [0, 1]")
        for v in lams:
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"decisions.lam: got {self.lam}, expected values in [0, 1]")
        if len(set(lams)) != len(lams):
            raise ValueError(f"decisions.lam: got {self.lam}, expected distinct values")
        return self

    @property
    def lams(self) -> list[float]:
        """``lam`` as a list (one value per robust policy)."""
        return list(self.lam) if isinstance(self.lam, list) else [self.lam]


class SweepConfig(_Strict):
    key: Literal["env.size", "demos.expert_pairs", "demos.expert_trajectories", "demos.training_pairs", "env.slip"]
    values: list[StrictInt | StrictFloat] = Field(min_length=1)
    """Numbers (not booleans, not text)."""

    @model_validator(mode="after")
    def _distinct(self) -> SweepConfig:
        # each value is one run per seed, named by the value: a repeated value (4 and 4.0 too) is one run twice
        if len(set(self.values)) != len(self.values):
            raise ValueError(f"sweep.values: got {self.values}, expected distinct values")
        return self


_LABEL = r"[A-Za-z0-9_.+-]+"
"""What may follow ``@`` in a methods key (``kdbirl@grid``)."""


class ExperimentConfig(_Strict):
    name: str = Field(min_length=1, pattern=r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$")
    """Names the experiment's subfolder of ``kdbirl run A B --out DIR``, so not ``.`` or ``..``."""
    seeds: list[StrictInt] = Field([0], min_length=1)
    """Integers (``true`` is no seed: YAML's booleans would pass for 1 and 0 otherwise)."""
    env: EnvConfig = EnvConfig()
    reward: RewardConfig
    demos: DemosConfig = DemosConfig()
    methods: dict[str, dict[str, Any]] = Field(min_length=1)
    metrics: MetricsConfig = MetricsConfig()
    sweep: SweepConfig | None = None
    decisions: DecisionsConfig | None = None
    """Robust policies, loss bounds and query rounds per method (:class:`DecisionsConfig`); ``None``: none."""
    show_progress: bool = True

    @model_validator(mode="after")
    def _check(self) -> ExperimentConfig:
        if any(s < 0 or s >= 2**63 for s in self.seeds):  # torch's generators take 64 bits; runs add offsets
            raise ValueError(f"seeds: got {self.seeds}, expected non-negative integers below 2**63")
        if len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"seeds: got {self.seeds}, expected distinct values")
        for key in self.methods:  # a label names files (sbc's DIR/sims/<key>/) and columns
            name, at, label = key.partition("@")
            if not name or (at and not re.fullmatch(_LABEL, label)):
                raise ValueError(f"methods: got key {key!r}, expected name@label with a label of "
                                 "letters, digits, '_', '-', '.', '+'")
        simulated = not self.demos.logged and self.demos.expert is None
        if simulated and self.reward.true is None and self.reward.target is None:
            raise ValueError("reward.true: got None, expected exactly one of 'true' and 'target' "
                             "(or demonstrations from demos.file, demos.minari or demos.expert)")
        if self.decisions is not None and self.decisions.query_rounds > 0 and not simulated:
            raise ValueError(f"decisions.query_rounds: got {self.decisions.query_rounds}, expected 0 without a "
                             "simulated expert (queries ask the expert of a true reward for its actions)")
        if self.env.name != "gridworld" or self.reward.true == "sample":  # other environments check their rewards when built (harness.check_inputs)
            return self
        sizes = [(self.env.size, "")]
        if self.sweep is not None and self.sweep.key == "env.size":
            sizes = [(int(v), f" {self.sweep_variant(v)}") for v in self.sweep.values]
        for size, variant in sizes:
            S = size * size
            if self.reward.family == "linear" and self.reward.true is not None and len(self.reward.true) != 2:
                raise ValueError(f"reward.true: got {len(self.reward.true)} values, expected 2 (beta)")
            if self.reward.family == "nonparametric" and self.reward.true is not None and len(self.reward.true) != S:
                raise ValueError(f"reward.true: got {len(self.reward.true)} values, expected {S} (one per state)"
                                 f"{variant}")
            if self.reward.target is not None and not all(0 <= c < size for c in self.reward.target):
                raise ValueError(f"reward.target: got {list(self.reward.target)}, expected cells in [0, {size})"
                                 f"{variant}")
        return self

    def method_settings(self) -> dict[str, MethodSettings]:
        """Validated settings per methods key."""
        out = {}
        for key, settings in self.methods.items():
            name = key.split("@", 1)[0]
            cls = get_method(name)
            try:
                out[key] = cls.Settings(**(settings or {}))
            except pydantic.ValidationError as exc:
                raise ConfigError.from_pydantic(exc, prefix=f"methods.{key}") from None
        return out

    def with_sweep_value(self, value: float | int) -> ExperimentConfig:
        """The config with the sweep's key set to ``value`` (validated again)."""
        data = self.model_dump()
        section, field = self.sweep.key.split(".")  # type: ignore[union-attr]
        data[section][field] = value
        try:
            return ExperimentConfig(**data)
        except pydantic.ValidationError as exc:
            err = ConfigError.from_pydantic(exc)
            raise ConfigError(err.key, err.value, f"{err.expected} {self.sweep_variant(value)}") from None

    def sweep_variant(self, value: float | int) -> str:
        """``(in sweep variant KEY=VALUE)``: what an error of one swept variant adds to its message."""
        return f"(in sweep variant {self.sweep.key}={value})"  # type: ignore[union-attr]


class _Raw(str):
    def __repr__(self) -> str:
        return str(self)


_UNION_TAGS = {"float", "int", "str", "bool"}
"""Names pydantic puts in an error's location for the branch of a union (``float | list[float]``)."""


def _key_text(part: Any) -> str:
    """A location part as the error shows it: a key that is blank or holds spaces or dots quoted (``' '``)."""
    text = str(part)
    return text if re.fullmatch(r"[^\s.]+", text) else repr(text)


class ConfigError(ValueError):
    """A config that does not validate: ``key``, the bad ``value`` and what was expected."""

    def __init__(self, key: str, value: Any, expected: str) -> None:
        self.key, self.value, self.expected = key, value, expected
        super().__init__(f"{key}: got {value!r}, expected {expected}")

    @classmethod
    def from_pydantic(cls, exc: pydantic.ValidationError, prefix: str = "") -> ConfigError:
        err = exc.errors()[0]
        # drop pydantic's union-branch tags ("constrained-float", "literal['a']", "float") from the location
        loc = ".".join(_key_text(p) for p in err["loc"]
                       if not (isinstance(p, str) and ("-" in p or "[" in p or p in _UNION_TAGS)))
        key = ".".join(p for p in (prefix, loc) if p) or "config"
        msg = err["msg"].removeprefix("Value error, ")
        value = err.get("input")
        ours = re.match(r"^([\w.\[\]]+): got (.*), expected (.*)$", msg)
        if ours:  # raised by our own validators, already in key/value/expected form
            inner = ".".join(p for p in (prefix, ours.group(1)) if p)
            return cls(inner, _Raw(ours.group(2)), ours.group(3))
        if err["type"] == "extra_forbidden":
            return cls(key, value, "no such key (unknown keys are errors)")
        if err["type"] == "missing":
            return cls(key, None, "a value (this key is required)")
        if isinstance(value, dict) and err["type"] == "value_error":
            return cls(key or "config", "...", msg)
        return cls(key, value, msg[0].lower() + msg[1:] if msg else "a valid value")


class _KeyLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that keeps mapping keys such as ``true`` as text and rejects a key
    written twice in one mapping.

    YAML 1.1 reads an unquoted ``true`` as a boolean, and the schema's
    ``reward.true`` key would otherwise arrive as ``True``. Values are loaded
    exactly as by ``yaml.safe_load``; nothing but plain data is constructed.
    """

    def construct_mapping(self, node, deep=False):
        for key_node, _ in node.value:
            if isinstance(key_node, yaml.ScalarNode) and key_node.tag == "tag:yaml.org,2002:bool":
                key_node.tag = "tag:yaml.org,2002:str"
        return super().construct_mapping(node, deep)

    def __init__(self, stream) -> None:
        super().__init__(stream)
        self._checked: set[int] = set()

    def flatten_mapping(self, node):
        # PyYAML keeps the last of two equal keys; a method (or any key) written twice would vanish
        # without a word. Checked on the mapping as written, before merges (``<<: *base``) add the
        # keys it may override, and once per node (merging flattens a node more than once).
        if id(node) not in self._checked:
            self._checked.add(id(node))
            seen = set()
            for key_node, _ in node.value:
                if isinstance(key_node, yaml.ScalarNode) and key_node.tag != "tag:yaml.org,2002:merge":
                    if key_node.value in seen:
                        line = key_node.start_mark.line + 1
                        raise yaml.constructor.ConstructorError(
                            None, None, f"duplicate key {key_node.value!r} (line {line})", key_node.start_mark)
                    seen.add(key_node.value)
        super().flatten_mapping(node)


def load_config(path: str | Path) -> ExperimentConfig:
    """Read and validate a YAML experiment file (``yaml.safe_load``).

    Raises:
        ConfigError: the file is missing, not YAML, or does not validate.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError("config", str(path), "an existing YAML file")
    try:
        data = yaml.load(path.read_text(encoding="utf-8"), Loader=_KeyLoader)  # a SafeLoader: see _KeyLoader
    except UnicodeDecodeError as exc:
        raise ConfigError("config", str(path), f"a UTF-8 text file ({exc.reason} at byte {exc.start})") from None
    except yaml.YAMLError as exc:
        raise ConfigError("config", str(path), f"valid YAML ({str(exc).splitlines()[0]})") from None
    demos = data.get("demos") if isinstance(data, dict) else None
    if isinstance(demos, dict) and isinstance(demos.get("file"), str) and not Path(demos["file"]).is_absolute():
        # a relative demonstrations file is relative to the config file
        data = {**data, "demos": {**demos, "file": str(path.parent / demos["file"])}}
    return parse_config(data)


def parse_config(data: Any) -> ExperimentConfig:
    """Validate a config mapping (experiment and every method's settings)."""
    if data is None:
        raise ConfigError("config", _Raw("an empty document"), "a mapping at the top level")
    if not isinstance(data, dict):
        raise ConfigError("config", type(data).__name__, "a mapping at the top level")
    try:
        cfg = ExperimentConfig.model_validate(data)  # (not **data: YAML keys may be numbers)
    except pydantic.ValidationError as exc:
        raise ConfigError.from_pydantic(exc) from None
    except ValueError as exc:  # a method name unknown to the registry
        raise ConfigError("config", "...", str(exc)) from None
    if cfg.sweep is not None:  # every swept variant must validate too, before anything runs
        for value in cfg.sweep.values:
            cfg.with_sweep_value(value)
    try:
        cfg.method_settings()
    except ConfigError:
        raise
    except ValueError as exc:
        if not str(exc).startswith("methods."):  # a method's plug-in failed to load: its own line
            raise
        key = str(exc).split(":", 1)[0]
        raise ConfigError(key, key.rsplit(".", 1)[-1], f"a registered method ({str(exc).split(', ', 1)[-1]})") from None
    return cfg


def as_config(cfg: ExperimentConfig | dict[str, Any] | str | Path) -> ExperimentConfig:
    """A validated config from a config, a mapping (as YAML gives it) or the path of a YAML file.

    Raises:
        ConfigError: the mapping or file does not validate.
    """
    if isinstance(cfg, ExperimentConfig):
        return cfg
    if isinstance(cfg, (str, Path)):
        return load_config(cfg)
    return parse_config(cfg)
