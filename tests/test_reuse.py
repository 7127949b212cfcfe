"""kdbirl.reuse: digests by value, the LRU memo, and KD-BIRL's training sets and tempering reused."""
from __future__ import annotations

import functools
from dataclasses import dataclass

import pytest
import torch

from kdbirl import LinearReward
from kdbirl.config import ExperimentConfig
from kdbirl.envs import gridworld_model
from kdbirl.harness import comparable_results, load_results, run_experiment, standalone_seconds
from kdbirl.pipeline import KDBIRL
from kdbirl.reuse import FixedCostMemo, NotDigestible, digest, reusing, try_digest


@dataclass(frozen=True)
class Box:
    low: torch.Tensor
    name: str


class Lazy:
    def __init__(self, x: torch.Tensor) -> None:
        self.x = x

    @functools.cached_property
    def doubled(self) -> torch.Tensor:
        return 2 * self.x

    def scaled(self, y: torch.Tensor) -> torch.Tensor:
        return self.x * y


def test_digest_is_by_value_down_to_tensor_bytes_and_dtype() -> None:
    f64 = functools.partial(torch.tensor, dtype=torch.float64)
    a = Box(f64([1.0, 2.0]), "a")
    assert digest(a, 3, {"k": [1, 2.5]}) == digest(Box(f64([1.0, 2.0]), "a"), 3, {"k": [1, 2.5]})
    assert digest(a) != digest(Box(f64([1.0, 2.0 + 1e-15]), "a"))
    assert digest(a) != digest(Box(torch.tensor([1.0, 2.0], dtype=torch.float32), "a"))
    assert digest(a) != digest(Box(f64([[1.0, 2.0]]), "a"))  # shape
    assert digest(1) != digest(1.0) != digest(True)
    assert digest({"a": 1, "b": 2}) == digest({"b": 2, "a": 1})
    assert digest({3, 1, 2}) == digest({1, 2, 3}) != digest({1, 2})
    assert digest(lambda v: v in {1, 2}) != digest(lambda v: v in {1, 3})  # a frozenset among the constants


def test_digest_walks_objects_and_methods_but_not_cached_values() -> None:
    lazy = Lazy(torch.arange(3.0))
    before = digest(lazy, lazy.scaled)
    _ = lazy.doubled  # a derived value filled in: the object is the same
    assert digest(lazy, lazy.scaled) == before
    assert digest(Lazy(torch.arange(3.0) + 1).scaled) != digest(lazy.scaled)
    shared = torch.ones(2)
    cyclic: dict = {}
    cyclic_obj = Lazy(shared)
    cyclic_obj.me = cyclic_obj  # a reference cycle terminates
    assert digest(cyclic_obj) == digest(cyclic_obj)
    assert isinstance(digest(lambda v, k=2: v * k), str)
    assert digest(lambda v, k=2: v * k) != digest(lambda v, k=3: v * k)
    del cyclic


def test_undigestible_inputs_give_no_key() -> None:
    with pytest.raises(NotDigestible, match="Generator"):
        digest(torch.Generator())
    assert try_digest(1, torch.Generator()) is None


def test_memo_is_least_recently_used_and_stores_nothing_without_a_key() -> None:
    memo = FixedCostMemo(capacity=2)
    calls = []

    def build(v):
        return lambda: calls.append(v) or v

    assert memo.get_or_build("x", "a", build("a")).reused is False
    assert memo.get_or_build("x", "b", build("b")).value == "b"
    hit = memo.get_or_build("x", "a", build("a2"))
    assert hit.reused and hit.value == "a" and hit.built_s >= 0.0
    memo.get_or_build("x", "c", build("c"))  # evicts b, the least recently used
    assert memo.get_or_build("x", "b", build("b2")).value == "b2"
    assert memo.get_or_build("y", "a", build("ya")).value == "ya"  # kinds do not share keys
    assert memo.get_or_build("x", None, build("n")).reused is False and memo.get_or_build("x", None, build("n2")).value == "n2"
    assert calls == ["a", "b", "c", "b2", "ya", "n", "n2"] and len(memo) == 2
    with pytest.raises(ValueError, match="capacity: got 0"):
        FixedCostMemo(capacity=0)


def test_memo_keeps_at_most_max_bytes_of_tensors() -> None:
    memo = FixedCostMemo(capacity=10, max_bytes=100)
    memo.get_or_build("x", "a", lambda: torch.zeros(8, dtype=torch.float64))  # 64 bytes
    memo.get_or_build("x", "b", lambda: Box(torch.zeros(4, dtype=torch.float64), "b"))  # 32 more: 96
    assert memo.nbytes == 96 and len(memo) == 2
    memo.get_or_build("x", "c", lambda: [torch.zeros(2, dtype=torch.float64)])  # 112 > 100: a goes
    assert memo.nbytes == 48 and memo.get_or_build("x", "a", lambda: "rebuilt").value == "rebuilt"
    memo.get_or_build("x", "big", lambda: torch.zeros(20, dtype=torch.float64))  # 160 bytes: never kept
    assert memo.get_or_build("x", "big", lambda: "again").value == "again"


def _counting(monkeypatch, module, name):
    calls = []
    original = getattr(module, name)
    monkeypatch.setattr(module, name, lambda *a, **k: calls.append(1) or original(*a, **k))
    return calls


def test_kdbirl_reuses_an_equal_training_set_and_tempering_only_inside_reusing(fig1_expert, monkeypatch) -> None:
    import kdbirl.pipeline as pipeline

    model, family, expert = fig1_expert
    built = _counting(monkeypatch, pipeline, "training_set")
    calibrated = _counting(monkeypatch, pipeline, "calibrate_tempering")
    settings = dict(horizon=8, inference="grid", grid_resolution=21, calibration_sims=30, calibration_points=256)
    alone = KDBIRL(model, family, **settings).fit(expert, seed=0, show_progress=False)
    with reusing(FixedCostMemo()):
        first = KDBIRL(model, family, **settings).fit(expert, seed=0, show_progress=False)
        again_kd = KDBIRL(gridworld_model(4), LinearReward(gridworld_model(4)), **settings)  # equal, not the same
        again = again_kd.fit(expert, seed=0, show_progress=False)
        assert (len(built), len(calibrated)) == (2, 2)
        assert again_kd.reused_s["data"] > 0 and again_kd.reused_s["fit"] > 0
        assert again.timings["data_reused"] == again_kd.reused_s["data"]
        KDBIRL(model, family, **settings).fit(expert, seed=1, show_progress=False)  # another seed: drawn anew
        KDBIRL(model, family, **{**settings, "calibration_sims": 40}).fit(expert, seed=0, show_progress=False)
        assert (len(built), len(calibrated)) == (3, 4)  # a new calibration on the reused set
    KDBIRL(model, family, **settings).fit(expert, seed=0, show_progress=False)  # outside: built again
    assert len(built) == 4
    for post in (first, again):
        assert torch.equal(post.weights, alone.weights) and post.diagnostics["tau"] == alone.diagnostics["tau"]


def test_a_sweep_with_reuse_gives_the_results_of_one_without(tmp_path) -> None:
    cfg = ExperimentConfig(**{
        "name": "reuse", "seeds": [0, 1], "env": {"size": 4, "slip": 0.0, "gamma": 0.9, "horizon": 8},
        "reward": {"family": "linear", "true": [-1.0, 1.0]},
        "demos": {"expert_pairs": 10, "agent": "optimal", "training_pairs": 400, "training_rewards": 40},
        "sweep": {"key": "demos.expert_pairs", "values": [10, 20]},
        "methods": {"kdbirl": {"inference": "grid", "grid_resolution": 21, "calibration_sims": 20,
                               "calibration_points": 128},
                    "kdbirl@paper": {"inference": "grid", "grid_resolution": 21, "calibration": "none"}},
        "metrics": {"posterior_evd_samples": 4}, "show_progress": False})
    runs = {}
    for reuse in (False, True):
        run_experiment(cfg, tmp_path / str(reuse), reuse=reuse)
        runs[reuse] = load_results(tmp_path / str(reuse))["runs"]
    assert comparable_results(runs[True]) == comparable_results(runs[False])
    reused = [rec["runtime_s"]["data_reused"] for run in runs[True] for rec in run["methods"].values()]
    assert sum(r > 0 for r in reused) == 6  # all but each seed's first KD-BIRL fit
    assert all(rec["runtime_s"]["data_reused"] == 0 for run in runs[False] for rec in run["methods"].values())


def test_standalone_seconds_add_back_what_was_reused() -> None:
    runtime = {"data": 0.5, "fit": 1.0, "total": 2.0, "data_reused": 3.0, "fit_reused": 4.0}
    assert standalone_seconds(runtime, "data") == 3.5
    assert standalone_seconds(runtime, "fit") == 5.0
    assert standalone_seconds(runtime, "total") == 9.0
    assert standalone_seconds({"sample": 1.0, "total": 1.0}, "sample") == 1.0
