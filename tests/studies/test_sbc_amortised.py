"""An amortised method (NPE) is trained once per SBC on a process pool (forked or spawned) and on
Ray too, with the serial run's records; the memo snapshot that carries the trained network to
the workers."""
from __future__ import annotations

import json

import pytest
import torch
import yaml

from kdbirl.cli import main
from kdbirl.config import as_config
from kdbirl.executors import ProcessExecutor, make_executor
from kdbirl.reuse import SHARED, FixedCostMemo, MemoSnapshot, memoised, reusing
from kdbirl.studies.sbc import record_path, run_sbc
from kdbirl.threads import use_single_thread

use_single_thread()  # the forked pool below needs torch on one thread here

SBC_CONFIG = {
    "name": "sbc-npe-pool", "seeds": [4],
    "env": {"size": 3, "gamma": 0.9, "horizon": 6},
    "reward": {"family": "linear", "true": [-1.0, 1.0], "prior": {"low": -1.0, "high": 1.0}},
    "demos": {"expert_pairs": 12, "training_pairs": 300, "training_rewards": 30},
    "methods": {"npe": {"simulations": 300, "max_num_epochs": 10, "num_samples": 200}},
    "show_progress": False,
}
SIMS = 5


def _records(out):
    return [json.loads(record_path(out, "npe", i).read_text())["record"] for i in range(SIMS)]


def _without_clocks(record):
    return {k: v for k, v in record.items() if k not in ("seconds", "timings")}


@pytest.fixture(scope="module")
def npe_registered():
    pytest.importorskip("sbi")
    from baselines.sbi import NPEMethod
    from kdbirl.methods import register_method

    register_method("npe", NPEMethod)  # the setup.cfg entry point, for a checkout not installed anew
    return NPEMethod


@pytest.fixture(scope="module")
def serial_records(npe_registered, tmp_path_factory):
    out = tmp_path_factory.mktemp("sbc-serial")
    SHARED.clear()  # no flow from an earlier test of this process
    run_sbc(as_config(SBC_CONFIG), out, SIMS, num_draws=9, show_progress=False)
    return _records(out)


@pytest.mark.filterwarnings("ignore:Maximum number of epochs")  # 10 epochs: a tiny flow, on purpose
@pytest.mark.parametrize("where", ["cli", pytest.param("spawn", marks=pytest.mark.slow),
                                   pytest.param("ray", marks=pytest.mark.slow)])
def test_a_pool_trains_npe_once_per_sbc_with_the_serial_records(where, serial_records, npe_registered, tmp_path,
                                                                 monkeypatch):
    from baselines.sbi import npe as npe_module

    if where == "ray":
        pytest.importorskip("ray")
    log = tmp_path / "trainings.log"
    real = npe_registered._train

    def counted(self, *args, **kwargs):  # a forked worker inherits this: its trainings would land in the log
        with open(log, "a") as f:
            f.write("trained\n")
        return real(self, *args, **kwargs)

    monkeypatch.setattr(npe_module.NPEMethod, "_train", counted)
    SHARED.clear()  # the pool's run must not find the serial run's flow here
    if where == "cli":  # what the Makefile runs: its pool forks here (one torch thread), so the log sees all
        config = tmp_path / "sbc.yaml"
        config.write_text(yaml.safe_dump(SBC_CONFIG))
        assert main(["sbc", str(config), "--sims", str(SIMS), "--draws", "9", "--out", str(tmp_path / "pool"),
                     "--executor", "process", "--workers", "2", "--no-progress"]) == 0
    else:
        with make_executor("ray", 2) if where == "ray" else ProcessExecutor(2, start_method=where) as pool:
            run_sbc(as_config(SBC_CONFIG), tmp_path / "pool", SIMS, num_draws=9, show_progress=False, executor=pool)
    assert log.read_text().count("trained") == 1  # here, before the pool's tasks
    pooled = _records(tmp_path / "pool")
    # the records say which fit trained (a spawned or Ray worker cannot log through the patch; its records do)
    trained = [r["sim"] for r in pooled if r["timings"]["fit"] > 0]
    assert trained == [0] == [r["sim"] for r in serial_records if r["timings"]["fit"] > 0]
    for r in pooled[1:]:
        assert r["timings"]["fit"] == 0 and r["timings"]["fit_reused"] == pooled[0]["timings"]["fit"] > 0
    assert [_without_clocks(r) for r in pooled] == [_without_clocks(r) for r in serial_records]


def test_a_snapshot_carries_what_a_block_asked_for_to_another_memo():
    here, there = FixedCostMemo(), FixedCostMemo()
    calls = []

    def build(value):
        calls.append(value)
        return torch.full((3,), float(value))

    with reusing(here):
        memoised("a", (1,), lambda: build(1))
        with here.recording() as used:
            memoised("a", (1,), lambda: build(1))  # reused: recorded all the same
            memoised("b", (2,), lambda: build(2))
    assert calls == [1, 2] and len(used) == 2
    snap = here.snapshot(used)
    assert isinstance(snap, MemoSnapshot) and len(snap) == 2
    assert there.preload(snap) == 2 and there.preload(snap) == 0  # the second time: nothing to add
    with reusing(there):
        got = memoised("b", (2,), lambda: build(99))
    assert calls == [1, 2] and got.reused and torch.equal(got.value, torch.full((3,), 2.0))
    assert there.hits == 1 and there.misses == 0


def test_a_snapshot_leaves_out_what_the_memo_did_not_keep_and_preload_respects_the_limits():
    small = FixedCostMemo(capacity=1, max_bytes=64)
    with reusing(small), small.recording() as used:
        memoised("big", (0,), lambda: torch.zeros(100))  # 800 bytes: built, never kept
        memoised("x", (1,), lambda: torch.zeros(2))
    snap = small.snapshot(used)
    assert len(used) == 2 and [kind for kind, _ in snap.keys] == ["x"]
    full = FixedCostMemo()
    with reusing(full), full.recording() as both:
        memoised("y", (1,), lambda: torch.zeros(2))
        memoised("z", (1,), lambda: torch.zeros(2))
    tiny = FixedCostMemo(capacity=1)
    assert tiny.preload(full.snapshot(both)) == 2 and len(tiny) == 1  # one in, then out for the next


@pytest.mark.parametrize("num_draws", [99, 40])
def test_bound_checks_give_loss_bound_values_from_one_evaluation_of_the_draws(num_draws):
    from kdbirl.decisions import loss_bound
    from kdbirl.envs import gridworld_model
    from kdbirl.mdp.planning import greedy_policy, value_iteration
    from kdbirl.studies.sbc import BOUND_DELTAS, bound_checks

    model = gridworld_model(4, slip=0.1, gamma=0.9)
    gen = torch.Generator().manual_seed(num_draws)
    truth = torch.randn(16, generator=gen, dtype=torch.float64)
    draws = truth + 0.7 * torch.randn(num_draws, 16, generator=gen, dtype=torch.float64)
    mean = draws.mean(0)
    out = bound_checks(model, truth, mean, draws)
    policy = greedy_policy(value_iteration(model, mean).q_values)
    expected = [loss_bound(model, policy, draws, delta=d).value for d in BOUND_DELTAS]
    assert out["values"] == [v if v != float("inf") else None for v in expected]
    assert (out["values"][0] is None) == (num_draws < 59)  # 40 draws: no order statistic at delta = 0.05
    assert out["holds"] == [out["true_evd"] <= v for v in expected]
