"""The sampled exact reference (kdbirl.metrics.reference.sampled_reference_posterior): any chain and draw
counts and any starting point either give chains * draws finite draws inside the prior box, or one
ValueError naming the field."""
from __future__ import annotations

import math

import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from kdbirl import LinearReward, expert_demonstrations
from kdbirl.envs import gridworld_model
from kdbirl.metrics.reference import sampled_reference_posterior

MODEL = gridworld_model(4)
FAMILY = LinearReward(MODEL)
EXPERT = expert_demonstrations(MODEL, FAMILY.rewards(torch.tensor([0.5, 1.0], dtype=torch.float64)), 8, horizon=8)

counts = st.one_of(st.integers(-3, 6), st.just(2.0), st.just(True), st.just("4"))
points = st.one_of(st.none(), st.lists(st.one_of(st.floats(-2.0, 2.0), st.just(math.nan), st.just(math.inf)),
                                       max_size=4),
                   st.lists(st.lists(st.floats(-1.0, 1.0), min_size=2, max_size=2), min_size=1, max_size=3))


@settings(deadline=None)  # examples: the profile (tests/fuzz/conftest.py)
@given(counts, counts, points)
def test_sampled_reference_succeeds_or_names_the_field(boundary, chains, draws, initial):
    init = None if initial is None else torch.tensor(initial, dtype=torch.float64)
    out = boundary(sampled_reference_posterior, MODEL, FAMILY, EXPERT, chains=chains, warmup=2, draws=draws,
                   initial=init)
    if isinstance(out, ValueError):
        assert str(out).split(":")[0] in ("chains", "draws", "initial")
        return
    assert isinstance(chains, int) and chains >= 2 and isinstance(draws, int) and draws >= 4
    assert out.param_samples.shape == (chains * draws, 2)
    assert bool(FAMILY.in_support(out.param_samples).all())
