"""Agents' demonstrations: data types, vectorised rollouts, the expert set,
the KD-BIRL training set, state-action encodings and safe storage.

Protocol (METHODS.md section 3): trajectories of ``horizon`` steps start from
the model's start distribution; the optimal agent samples uniformly among the
actions within ``1e-8`` of ``max_a Q``; the Boltzmann agent samples from
``softmax(alpha Q)``. Trajectories are cut into ``(s, a, s', a')`` pairs,
keeping trajectory ids; the last pair of each trajectory has no ``a'``
(stored as ``-1``). A set of ``n`` pairs takes ``ceil(n / horizon)`` whole
trajectories and keeps the first ``n`` pairs.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import torch
from torch import Tensor

from kdbirl import io
from kdbirl.mdp.model import TabularMDP
from kdbirl.executors import Executor, SerialExecutor, Task, raise_failures
from kdbirl.mdp.optimality import optimal_policies
from kdbirl.mdp.planning import boltzmann_policy, value_iteration
from kdbirl.mdp.checks import check_reward
from kdbirl.rewards import RewardFamily
from kdbirl.validate import check_float, check_int, check_seed

_POLICY_ATOL = 1e-6
"""How far a policy row's sum may be from one (float32 policies included)."""

Agent = Literal["optimal", "boltzmann"]
Encoding = Literal["coords_move", "onehot"]


def _check_long(name: str, t: Tensor, n: int | None = None) -> Tensor:
    t = torch.as_tensor(t)
    if t.ndim != 1 or (n is not None and t.shape[0] != n):
        raise ValueError(f"{name}: got shape {tuple(t.shape)}, expected [{n if n is not None else 'n'}]")
    if t.is_floating_point():
        raise ValueError(f"{name}: got dtype {t.dtype}, expected an integer tensor")
    return t.long()


@dataclass(frozen=True)
class Trajectories:
    """``N`` trajectories of equal length ``T``."""

    states: Tensor
    """``[N, T + 1]`` long: ``s_0 .. s_T``."""
    actions: Tensor
    """``[N, T]`` long: ``a_0 .. a_{T-1}``."""

    def __post_init__(self) -> None:
        if self.states.ndim != 2 or self.actions.ndim != 2:
            raise ValueError("states, actions: expected [N, T + 1] and [N, T] tensors")
        if self.states.shape[0] != self.actions.shape[0] or self.states.shape[1] != self.actions.shape[1] + 1:
            raise ValueError(
                f"states: got shape {tuple(self.states.shape)} with actions {tuple(self.actions.shape)}, expected [N, T + 1] and [N, T]"
            )

    def to_pairs(self) -> Demonstrations:
        """All ``(s_t, a_t, s_{t+1}, a_{t+1})`` in trajectory order."""
        N, T = self.actions.shape
        next_actions = torch.cat([self.actions[:, 1:], torch.full((N, 1), -1, dtype=torch.long)], dim=1)
        ids = torch.arange(N).repeat_interleave(T)
        return Demonstrations(
            states=self.states[:, :-1].reshape(-1),
            actions=self.actions.reshape(-1),
            next_states=self.states[:, 1:].reshape(-1),
            next_actions=next_actions.reshape(-1),
            trajectory_ids=ids,
        )


@dataclass(frozen=True)
class Demonstrations:
    """``n`` state-action pairs with their successors and trajectory ids."""

    states: Tensor
    """``[n]`` long state indices ``s``."""
    actions: Tensor
    """``[n]`` long actions ``a``."""
    next_states: Tensor
    """``[n]`` long ``s'``."""
    next_actions: Tensor
    """``[n]`` long ``a'``; ``-1`` where the trajectory ends (no next action)."""
    trajectory_ids: Tensor
    """``[n]`` long id of the trajectory each pair comes from."""
    observations: Tensor | None = None
    """``[n, p]`` float64 continuous observation of ``s`` (a control task's
    state, whose ``states`` are its discretisation's), or ``None`` (tabular data)."""
    next_observations: Tensor | None = None
    """``[n, p]`` float64 observation of ``s'`` (with ``observations``)."""

    def __post_init__(self) -> None:
        n = torch.as_tensor(self.states).shape[0] if torch.as_tensor(self.states).ndim == 1 else None
        for name in ("states", "actions", "next_states", "next_actions", "trajectory_ids"):
            object.__setattr__(self, name, _check_long(name, getattr(self, name), n))
        if (self.observations is None) != (self.next_observations is None):
            raise ValueError("next_observations: expected observations and next_observations together (or neither)")
        for name in ("observations", "next_observations"):
            t = getattr(self, name)
            if t is None:
                continue
            t = torch.as_tensor(t, dtype=torch.float64)
            if t.ndim != 2 or t.shape[0] != self.states.shape[0]:
                raise ValueError(f"{name}: got shape {tuple(t.shape)}, expected [{self.states.shape[0]}, p]")
            if not bool(torch.isfinite(t).all()):
                raise ValueError(f"{name}: got a non-finite value, expected finite observations")
            object.__setattr__(self, name, t)

    def __len__(self) -> int:
        return self.states.shape[0]

    def validate_for(self, n_states: int, n_actions: int) -> None:
        """Raise ``ValueError`` if any state or action is out of range."""
        if len(self) == 0:
            raise ValueError("demonstrations: got an empty set, expected at least one pair")
        for name, t, hi, lo in (
            ("states", self.states, n_states, 0),
            ("next_states", self.next_states, n_states, 0),
            ("actions", self.actions, n_actions, 0),
            ("next_actions", self.next_actions, n_actions, -1),
        ):
            bad = (t < lo) | (t >= hi)
            if bad.any():
                raise ValueError(
                    f"demonstrations.{name}: value {int(t[bad][0])} out of range, expected [{max(lo, 0)}, {hi})"
                )

    def subset(self, index: Tensor | slice) -> Demonstrations:
        obs = (None, None) if self.observations is None else (self.observations[index], self.next_observations[index])
        return Demonstrations(
            self.states[index], self.actions[index], self.next_states[index],
            self.next_actions[index], self.trajectory_ids[index], *obs,
        )

    def quadruples(self) -> Demonstrations:
        """Only the pairs that have a next action (AVRIL's ``(s, a, s', a')``)."""
        return self.subset(self.next_actions >= 0)

    def to_tensors(self, prefix: str = "") -> dict[str, Tensor]:
        out = {
            f"{prefix}states": self.states, f"{prefix}actions": self.actions,
            f"{prefix}next_states": self.next_states, f"{prefix}next_actions": self.next_actions,
            f"{prefix}trajectory_ids": self.trajectory_ids,
        }
        if self.observations is not None:
            out.update({f"{prefix}observations": self.observations, f"{prefix}next_observations": self.next_observations})
        return out

    @classmethod
    def from_tensors(cls, tensors: dict[str, Tensor], prefix: str = "") -> Demonstrations:
        return cls(*(tensors[f"{prefix}{k}"] for k in ("states", "actions", "next_states", "next_actions", "trajectory_ids")),
                   *(tensors.get(f"{prefix}{k}") for k in ("observations", "next_observations")))

    def save(self, path: str | Path, metadata: dict | None = None) -> None:
        """Write atomically to a safetensors file."""
        io.save_tensors(path, self.to_tensors(), kind="demonstrations", metadata=metadata)

    @classmethod
    def load(cls, path: str | Path) -> Demonstrations:
        tensors, _ = io.load_tensors(path, kind="demonstrations")
        return cls.from_tensors(tensors)


@dataclass(frozen=True)
class TrainingSet:
    """KD-BIRL's training set: pairs from agents optimal for ``K`` known rewards."""

    pairs: Demonstrations
    """``m`` pairs."""
    reward_params: Tensor
    """``[K, d]`` float64 parameters of the training rewards."""
    rewards: Tensor
    """``[K, S]`` float64 the training rewards over states."""
    reward_index: Tensor
    """``[m]`` long, which reward produced each pair."""
    model: TabularMDP = field(repr=False, compare=False)
    """The model the pairs were generated on (not saved; pass it to :meth:`load`)."""

    def __post_init__(self) -> None:
        m, K = len(self.pairs), self.reward_params.shape[0]
        if self.rewards.shape != (K, self.model.n_states):
            raise ValueError(f"rewards: got shape {tuple(self.rewards.shape)}, expected ({K}, {self.model.n_states})")
        idx = _check_long("reward_index", self.reward_index, m)
        if m and (idx.min() < 0 or idx.max() >= K):
            raise ValueError(f"reward_index: values must lie in [0, {K})")

    def __len__(self) -> int:
        return len(self.pairs)

    @property
    def pair_reward_params(self) -> Tensor:
        """``[m, d]`` the parameters of the reward behind each pair."""
        return self.reward_params[self.reward_index]

    def save(self, path: str | Path, metadata: dict | None = None) -> None:
        tensors = self.pairs.to_tensors("pairs.")
        tensors.update(reward_params=self.reward_params, rewards=self.rewards, reward_index=self.reward_index)
        io.save_tensors(path, tensors, kind="training_set", metadata=metadata)

    @classmethod
    def load(cls, path: str | Path, model: TabularMDP) -> TrainingSet:
        tensors, _ = io.load_tensors(path, kind="training_set")
        return cls(
            Demonstrations.from_tensors(tensors, "pairs."),
            tensors["reward_params"], tensors["rewards"], tensors["reward_index"], model,
        )


def as_generator(seed: int | torch.Generator) -> torch.Generator:
    """``seed`` itself if it is a generator, else a new generator seeded with it."""
    if isinstance(seed, torch.Generator):
        return seed
    return torch.Generator().manual_seed(check_seed("seed", seed))


def _sample(probs: Tensor, generator: torch.Generator) -> Tensor:
    """One categorical draw per row of ``probs [N, C]`` by inverse CDF."""
    u = torch.rand(probs.shape[0], 1, dtype=probs.dtype, generator=generator)
    idx = (probs.cumsum(-1) < u).sum(-1)
    return idx.clamp_(max=probs.shape[-1] - 1)


def _sample_one(probs: Tensor, n: int, generator: torch.Generator) -> Tensor:
    """``n`` draws from one distribution ``probs [C]``: :func:`_sample` of ``probs`` repeated ``n``
    times (the same uniforms, the same CDF, a row's cumulative sum being the same sequential sum),
    by a binary search in the one CDF instead of ``n C`` comparisons (the start state of every
    trajectory: ``n C`` is 4.5 million at l = 64 for the training set)."""
    u = torch.rand(n, 1, dtype=probs.dtype, generator=generator)
    idx = torch.searchsorted(probs.cumsum(-1), u[:, 0])  # the entries below u: the CDF does not decrease
    return idx.clamp_(max=probs.shape[-1] - 1)


def rollout(
    model: TabularMDP,
    policies: Tensor,
    n_trajectories: int,
    horizon: int,
    *,
    seed: int | torch.Generator = 0,
) -> tuple[Trajectories, Tensor]:
    """Roll out ``n_trajectories`` per policy, all policies at once.

    Args:
        policies: ``[K, S, A]`` stochastic policies (or ``[S, A]``).
        n_trajectories: per policy.
        horizon: steps per trajectory ``T``.
        seed: integer seed or a ``torch.Generator``.

    Returns:
        ``(trajectories, policy_index)``: ``K * n_trajectories`` trajectories,
        grouped by policy, and ``[K * n_trajectories]`` the policy of each.
    """
    n_trajectories = check_int("n_trajectories", n_trajectories, minimum=1)
    horizon = check_int("horizon", horizon, minimum=1)
    gen = as_generator(seed)
    pol = policies[None] if policies.ndim == 2 else policies
    K, S, A = pol.shape
    if (S, A) != (model.n_states, model.n_actions):
        raise ValueError(f"policies: got shape {tuple(policies.shape)}, expected [K, {model.n_states}, {model.n_actions}]")
    pol = pol.to(torch.float64)
    sums = pol.sum(-1)  # finite only where every entry of the row is (a NaN or an infinity reaches the sum)
    if (not bool(torch.isfinite(sums).all()) or float(pol.amin()) < 0
            or not torch.allclose(sums, torch.ones((), dtype=torch.float64), rtol=0.0, atol=_POLICY_ATOL)):
        raise ValueError("policies: got rows that are not probability distributions over actions, expected "
                         f"finite non-negative values summing to one (within {_POLICY_ATOL:g}) per state")
    owner = torch.arange(K).repeat_interleave(n_trajectories)
    N = owner.shape[0]
    states = torch.empty(N, horizon + 1, dtype=torch.long)
    actions = torch.empty(N, horizon, dtype=torch.long)
    s = _sample_one(model.start_distribution, N, gen)
    # next states by inverse CDF over the successor lists: O(k) per step, and the same draw as
    # over the dense row P[s, a] (the lists are in state order, see TabularMDP.successors)
    index, prob = model.successors()
    for t in range(horizon):
        states[:, t] = s
        a = _sample(pol[owner, s], gen)
        actions[:, t] = a
        s = index[s, a, _sample(prob[s, a], gen)]
    states[:, horizon] = s
    return Trajectories(states, actions), owner


def agent_policy(model: TabularMDP, rewards: Tensor, agent: Agent = "optimal", alpha: float = 1.0, **vi_kwargs) -> Tensor:
    """Policies ``[K, S, A]`` of the optimal or Boltzmann agent for rewards ``[K, S]``.

    The optimal agent's tie sets come from :func:`kdbirl.mdp.optimality.optimal_policies`
    (value iteration stopped once they are certified); the Boltzmann agent needs
    ``Q*`` itself, from :func:`kdbirl.mdp.planning.value_iteration`. ``vi_kwargs``
    (``tol``, ``max_iter``) go to either.
    """
    R = check_reward("rewards", rewards, model.n_states).reshape(-1, model.n_states)
    if agent == "optimal":
        return optimal_policies(model, R, **vi_kwargs).policy
    if agent == "boltzmann":
        return boltzmann_policy(value_iteration(model, R, **vi_kwargs).q_values, alpha)
    raise ValueError(f"agent: got {agent!r}, expected 'optimal' or 'boltzmann'")


def expert_demonstrations(
    model: TabularMDP,
    reward: Tensor,
    n_pairs: int,
    *,
    horizon: int,
    agent: Agent = "optimal",
    alpha: float = 1.0,
    seed: int | torch.Generator = 0,
) -> Demonstrations:
    """``n_pairs`` pairs from the optimal (or Boltzmann) agent for ``reward [S]``."""
    n_pairs = check_int("n_pairs", n_pairs, minimum=1)
    horizon = check_int("horizon", horizon, minimum=1)
    if agent == "boltzmann":
        check_float("alpha", alpha, low=0.0, low_open=True)
    reward = check_reward("reward", reward, model.n_states)
    if reward.ndim != 1:
        raise ValueError(f"reward: got shape {tuple(reward.shape)}, expected [{model.n_states}]")
    policy = agent_policy(model, reward, agent, alpha)
    trajs, _ = rollout(model, policy, math.ceil(n_pairs / horizon), horizon, seed=seed)
    return trajs.to_pairs().subset(slice(0, n_pairs))


@dataclass(frozen=True)
class _TrainingChunk:
    """One chunk's pairs (trajectory ids and owners local to the chunk)."""

    pairs: Demonstrations
    owner: Tensor
    """``[n]`` long, the reward (within the chunk) behind each pair."""


def _training_chunk(model: TabularMDP, rewards: Tensor, agent: Agent, alpha: float, n_traj: int, horizon: int,
                    per_reward: int, seed: int) -> _TrainingChunk:
    """Solve ``rewards [k, S]`` and keep the first ``per_reward`` pairs of each (an executor task)."""
    trajs, owner = rollout(model, agent_policy(model, rewards, agent, alpha), n_traj, horizon, seed=seed)
    pairs = trajs.to_pairs()
    pair_owner = owner.repeat_interleave(horizon)
    keep = torch.arange(len(pairs)) - pair_owner * n_traj * horizon < per_reward  # in trajectory order
    return _TrainingChunk(pairs.subset(keep), pair_owner[keep])


def training_set(
    model: TabularMDP,
    family: RewardFamily,
    n_rewards: int,
    n_pairs: int,
    *,
    horizon: int,
    agent: Agent = "optimal",
    alpha: float = 1.0,
    seed: int | torch.Generator = 0,
    chunk_size: int = 256,
    show_progress: bool = True,
    executor: Executor | None = None,
    reward_params: Tensor | None = None,
) -> TrainingSet:
    """Draw ``K = n_rewards`` parameters from the prior, solve them in chunks,
    roll out, and keep ``m = n_pairs`` pairs in all (``ceil(m / K)`` per reward,
    the surplus trimmed from the last rewards' trajectories' ends).

    ``reward_params`` (``[K, d]``, optional): the training rewards' parameters given instead of
    drawn (KD-BIRL's second round draws them from a truncated prior,
    :class:`kdbirl.pipeline.KDBIRL` with ``rounds: 2``); their agents are solved and rolled out
    exactly as drawn ones, ``seed`` then seeding only the rollouts.

    Seeding: ``seed`` draws the ``K`` parameters, then one rollout seed per
    chunk of ``chunk_size`` rewards; each chunk is rolled out from its own
    seed. The chunks are independent tasks of ``executor`` (default: serial,
    here), so the set is bit-identical on every executor for the same
    ``seed`` and ``chunk_size``. (Before the executors, one generator ran
    through all chunks in turn; sets drawn then differ from today's.)
    """
    K = check_int("n_rewards", n_rewards, minimum=1)
    m = check_int("n_pairs", n_pairs, minimum=1)
    horizon = check_int("horizon", horizon, minimum=1)
    chunk_size = check_int("chunk_size", chunk_size, minimum=1)
    gen = as_generator(seed)
    if reward_params is None:
        params = family.sample_prior(K, generator=gen)
    else:
        params = torch.as_tensor(reward_params)
        if params.shape != (K, family.dim) or not params.is_floating_point() or not bool(torch.isfinite(params).all()):
            raise ValueError(f"reward_params: got shape {tuple(params.shape)} ({params.dtype}), expected finite "
                             f"floats of shape [{K}, {family.dim}] (n_rewards, the family's dimension)")
        params = params.to(torch.float64)
    rewards = family.rewards(params)
    per_reward = math.ceil(m / K)
    n_traj = math.ceil(per_reward / horizon)
    starts = range(0, K, chunk_size)
    chunk_seeds = torch.randint(0, 2**62, (len(starts),), generator=gen).tolist()
    tasks = [Task(f"chunk-{i}", _training_chunk,
                  (model, rewards[start : start + chunk_size], agent, alpha, n_traj, horizon, per_reward, chunk_seeds[i]))
             for i, start in enumerate(starts)]
    chunks = raise_failures((executor or SerialExecutor()).run(tasks, show_progress=show_progress,
                                                               desc="training set", unit="chunk"))
    pairs = concat_demonstrations([Demonstrations(c.pairs.states, c.pairs.actions, c.pairs.next_states, c.pairs.next_actions,
                                    c.pairs.trajectory_ids + start * n_traj) for c, start in zip(chunks, starts)])
    owner = torch.cat([c.owner + start for c, start in zip(chunks, starts)])
    if len(pairs) > m:  # drop the surplus evenly from the end of the rewards' blocks
        excess = len(pairs) - m
        rank = torch.arange(len(pairs)) % per_reward
        drop = (rank == per_reward - 1) & (owner >= K - excess)
        pairs, owner = pairs.subset(~drop), owner[~drop]
    return TrainingSet(pairs, params, rewards, owner, model)


def join_training_sets(parts: list[TrainingSet]) -> TrainingSet:
    """One training set holding the rewards and pairs of ``parts`` in order (all on one model).

    Reward ``k`` of part ``p`` becomes reward ``K_0 + ... + K_{p-1} + k``; trajectory ids are
    shifted so that no two parts share one. The pairs stay grouped by reward, in each agent's
    trajectory order, as :func:`training_set` keeps them (what the calibration's training agents
    need, :func:`kdbirl.likelihood.tempering.training_simulations`).
    """
    if not parts:
        raise ValueError("parts: got an empty list, expected at least one TrainingSet")
    model = parts[0].model
    if any(p.model is not model for p in parts):
        raise ValueError("parts: got training sets on different models, expected one model")
    pairs, owners, shift_r, shift_t = [], [], 0, 0
    for p in parts:
        q = p.pairs
        pairs.append(Demonstrations(q.states, q.actions, q.next_states, q.next_actions, q.trajectory_ids + shift_t))
        owners.append(p.reward_index + shift_r)
        shift_r += p.reward_params.shape[0]
        shift_t += int(q.trajectory_ids.max()) + 1 if len(q) else 0
    return TrainingSet(concat_demonstrations(pairs), torch.cat([p.reward_params for p in parts]),
                       torch.cat([p.rewards for p in parts]), torch.cat(owners), model)


def concat_demonstrations(parts: list[Demonstrations]) -> Demonstrations:
    """The pairs of ``parts`` one after another (trajectory ids kept as they are)."""
    obs = all(p.observations is not None for p in parts)
    keys = ("states", "actions", "next_states", "next_actions", "trajectory_ids") + \
        (("observations", "next_observations") if obs else ())
    return Demonstrations(*(torch.cat([getattr(p, k) for p in parts]) for k in keys))


def encode_pairs(model: TabularMDP, states: Tensor, actions: Tensor, encoding: Encoding = "coords_move") -> Tensor:
    """Encode pairs as vectors ``[n, d_x]`` (float64).

    - ``coords_move``: ``(coords(s), move(a))``, e.g. ``(x, y, dx, dy)`` on Gridworld.
    - ``onehot``: one-hot state (``S``) then one-hot action (``A``).
    """
    states = _check_index("states", states, model.n_states)
    actions = _check_index("actions", actions, model.n_actions)
    if states.shape != actions.shape:
        raise ValueError(f"actions: got shape {tuple(actions.shape)}, expected the shape of states, {tuple(states.shape)}")
    if encoding == "coords_move":
        if model.action_moves is None:
            raise ValueError("encoding: 'coords_move' needs a model with action_moves; use 'onehot'")
        return torch.cat([model.state_coords[states], model.action_moves[actions]], dim=-1)
    if encoding == "onehot":
        return torch.cat([
            torch.nn.functional.one_hot(states, model.n_states),
            torch.nn.functional.one_hot(actions, model.n_actions),
        ], dim=-1).to(torch.float64)
    raise ValueError(f"encoding: got {encoding!r}, expected 'coords_move' or 'onehot'")


def encoding_action_dims(model: Any, encoding: Encoding = "coords_move") -> int:
    """How many trailing columns of :func:`encode_pairs`'s vectors encode the action (the rest the state).

    ``coords_move``: the width of ``model.action_moves``; ``onehot``: ``model.n_actions``.
    The conditional CKDE (:class:`kdbirl.likelihood.CKDELikelihood`, ``conditional=True``) splits there.
    """
    if encoding == "coords_move":
        if model.action_moves is None:
            raise ValueError("encoding: 'coords_move' needs a model with action_moves; use 'onehot'")
        return int(model.action_moves.shape[1])
    if encoding == "onehot":
        return int(model.n_actions)
    raise ValueError(f"encoding: got {encoding!r}, expected 'coords_move' or 'onehot'")


def _check_index(name: str, value: Any, n: int) -> Tensor:
    """Integer indices in ``[0, n)`` as a long tensor (a negative index would silently wrap around)."""
    t = torch.as_tensor(value)
    if t.is_floating_point() or t.is_complex() or t.dtype == torch.bool:
        raise ValueError(f"{name}: got dtype {t.dtype}, expected integer indices")
    t = t.long()
    if t.numel() and (int(t.min()) < 0 or int(t.max()) >= n):
        bad = t[(t < 0) | (t >= n)][0]
        raise ValueError(f"{name}: got index {int(bad)}, expected integers in [0, {n})")
    return t


def state_occupancy(pairs: Demonstrations, n_states: int) -> Tensor:
    """``[S]`` share of the pairs in each state (the paper's demonstration density)."""
    return torch.bincount(pairs.states, minlength=n_states).to(torch.float64) / max(len(pairs), 1)
