"""CKDELikelihood's constructor and calls under random inputs: shapes, dtypes, NaN and inf,
bandwidths and metrics; what is built evaluates to finite log-likelihoods of the right shape."""
from __future__ import annotations

import math

import numpy as np
import torch
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from kdbirl.likelihood import CKDELikelihood

DTYPES = [np.float64, np.float32, np.float16, np.int64, np.int32, np.bool_, np.complex64]
ELEMENTS = st.floats(-1e3, 1e3, allow_nan=False) | st.sampled_from([0.0, 1e-300, -1e-300, 1e300, math.nan,
                                                                       math.inf, -math.inf])
BANDWIDTHS = (st.floats(allow_nan=True, allow_infinity=True) | st.sampled_from(["silverman", "scott", "junk", ""])
              | st.none() | st.booleans() | st.integers(-2, 3) | st.just([0.1]))
METRICS = st.sampled_from(["euclidean", "cosine", "manhattan", None, 3])
SHAPES = st.sampled_from([(1, 1), (3, 2), (6, 2), (5, 3), (0, 2), (4,), (2, 2, 2), ()])


def matrices(shape=None):
    shape = SHAPES if shape is None else st.just(shape)

    def cast(args):
        dtype, a = args
        with np.errstate(all="ignore"):  # what a float64 array becomes in that dtype (an overflow: inf)
            return a.astype(dtype) if np.dtype(dtype).kind in "fc" else np.nan_to_num(a).clip(-99, 99).astype(dtype)
    return st.tuples(st.sampled_from(DTYPES), shape.flatmap(lambda s: hnp.arrays(np.float64, s, elements=ELEMENTS))
                     ).map(cast)


def as_input(a: np.ndarray, kind: str):
    if kind == "tensor" and a.dtype != np.complex64:
        return torch.as_tensor(a)
    return a if kind == "array" else a.tolist()


@given(matrices(), matrices(), st.sampled_from(["tensor", "array", "list"]), BANDWIDTHS, BANDWIDTHS, METRICS, METRICS,
       st.integers(0, 3), st.data())
def test_constructor_and_calls_succeed_or_name_the_field(boundary, train_x, train_r, kind, h, h_r, metric_s,
                                                         metric_r, n_expert, data):
    lik = boundary(CKDELikelihood, as_input(train_x, kind), as_input(train_r, kind), state_bandwidth=h,
                   reward_bandwidth=h_r, state_metric=metric_s, reward_metric=metric_r)
    if isinstance(lik, ValueError):
        return
    assert math.isfinite(lik.state_bandwidth) and lik.state_bandwidth > 0
    assert math.isfinite(lik.reward_bandwidth) and lik.reward_bandwidth > 0
    d_x, d_r = lik.input_dim, lik.reward_dim
    expert = data.draw(matrices(data.draw(st.sampled_from([(n_expert, d_x), (2, d_x + 1), (3, d_x)]))))
    rewards = data.draw(matrices(data.draw(st.sampled_from([(2, d_r), (d_r,), (1, d_r + 1), (0, d_r)]))))
    expert_t, rewards_t = as_input(expert, "tensor"), as_input(rewards, "tensor")
    value = boundary(lik, expert_t, rewards_t)
    if isinstance(value, ValueError):
        return
    B = () if np.ndim(rewards) == 1 else (np.shape(rewards)[0],)
    assert tuple(value.shape) == B
    assert not torch.isnan(value).any(), value  # finite inputs: a number or -inf, never NaN
    per_pair = boundary(lik.per_pair, None, rewards_t)
    assert not isinstance(per_pair, ValueError)
    assert torch.allclose(per_pair.sum(-1), value, rtol=1e-6, atol=1e-6, equal_nan=False) or \
        not torch.isfinite(value).all()


@given(st.sampled_from(["state_bandwidth", "reward_bandwidth", "memory_budget_bytes"]), BANDWIDTHS)
def test_setting_hyperparameters_succeeds_or_names_the_field(boundary, name, value):
    lik = CKDELikelihood(torch.rand(6, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0)),
                         torch.rand(6, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(1)))
    lik.set_expert(torch.rand(3, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(2)))
    before = getattr(lik, name)
    result = boundary(setattr, lik, name, value)
    if isinstance(result, ValueError):
        assert getattr(lik, name) == before  # a rejected value changes nothing
        assert result.args[0].startswith(f"{name}: ")
    value_after = lik(None, torch.tensor([0.5, 0.5], dtype=torch.float64))
    assert torch.isfinite(value_after)


LEAVE_OUT = (st.tuples(st.sampled_from([np.int64, np.int32, np.int8, np.float64, np.bool_]),
                       hnp.arrays(np.int64, st.sampled_from([(3,), (2,), (3, 1), ()]), elements=st.integers(-3, 7)))
             .map(lambda args: args[1].astype(args[0]))
             | st.lists(st.integers(-3, 7) | st.floats(allow_nan=True) | st.none(), min_size=0, max_size=4))


@given(LEAVE_OUT, st.booleans(), st.sampled_from(["cosine", "euclidean"]))
def test_leave_out_succeeds_or_names_the_field(boundary, leave_out, conditional, metric):
    """``set_expert(leave_out=...)``: any array or list either caches (then every per-pair value is a
    number or -inf, and they sum to the log-likelihood) or is one ValueError naming ``leave_out``."""
    g = torch.Generator().manual_seed(0)
    train = torch.cat([torch.randint(0, 4, (12, 2), generator=g).double(), torch.zeros(12, 2, dtype=torch.float64)], 1)
    lik = CKDELikelihood(train, torch.rand(12, 2, dtype=torch.float64, generator=g).repeat_interleave(3, 0)[:12],
                         reward_metric=metric, conditional=conditional, action_dims=2, state_bandwidth=0.3)
    expert = train[:3] + 0.1
    lo = torch.as_tensor(leave_out) if isinstance(leave_out, np.ndarray) else leave_out
    result = boundary(lik.set_expert, expert, leave_out=lo)
    if isinstance(result, ValueError):
        assert str(result).startswith("leave_out: ")
        return
    rewards = torch.rand(5, 2, dtype=torch.float64, generator=g)
    per_pair = lik.per_pair(None, rewards)
    assert per_pair.shape == (5, 3) and not torch.isnan(per_pair).any()
    torch.testing.assert_close(per_pair.sum(1), lik(None, rewards), rtol=1e-9, atol=1e-9)


_LOO_G = torch.Generator().manual_seed(3)
_LOO_TRAIN = torch.cat([torch.randint(0, 3, (16, 2), generator=_LOO_G).double(),
                        torch.eye(2, dtype=torch.float64)[torch.randint(0, 2, (16,), generator=_LOO_G)]], 1)
_LOO_TRAIN[12:] = torch.tensor([[9.0, 9.0, 1.0, 0.0], [9.0, 9.0, 0.0, 1.0], [9.0, 9.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
_LOO_PARAMS = torch.rand(4, 2, dtype=torch.float64, generator=_LOO_G) * 2 - 1
_LOO_INDEX = torch.arange(4).repeat_interleave(4)  # agent 3 alone visits (9, 9)
_LOO_EXPERT = torch.cat([_LOO_TRAIN[::3], torch.tensor([[9.0, 9.0, 0.0, 1.0], [5.0, 5.0, 1.0, 0.0]])])


def _conditional_fit(keep: torch.Tensor, h: float) -> CKDELikelihood:
    return CKDELikelihood(_LOO_TRAIN[keep], _LOO_PARAMS[_LOO_INDEX[keep]], conditional=True, action_dims=2,
                          state_bandwidth=h, reward_bandwidth=0.4)


@given(st.lists(st.integers(-1, 3), min_size=_LOO_EXPERT.shape[0], max_size=_LOO_EXPERT.shape[0]),
       st.sampled_from([0.05, 0.3, 2.0]))
def test_conditional_leave_out_equals_the_refits(leave_out, h):
    """Any valid ``leave_out`` on the conditional CKDE: each pair scores the CKDE refitted without its agent."""
    lik = _conditional_fit(torch.ones(16, dtype=torch.bool), h)
    leave = torch.tensor(leave_out)
    lik.set_expert(_LOO_EXPERT, leave_out=leave)
    rewards = torch.tensor([[0.5, -0.2], [-1.0, 0.3], [0.1, 0.9]], dtype=torch.float64)
    per_pair = lik.per_pair(None, rewards)
    for k in torch.unique(leave).tolist():
        agent = -1 if k < 0 else int(torch.nonzero((_LOO_PARAMS == lik.training_rewards[k]).all(1)).reshape(-1)[0])
        refit = _conditional_fit(_LOO_INDEX != agent, h)
        at = leave == k
        torch.testing.assert_close(per_pair[:, at], refit.per_pair(_LOO_EXPERT[at], rewards), rtol=1e-12, atol=1e-10)


_SETS_LIK = CKDELikelihood(torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]], dtype=torch.float64),
                           torch.tensor([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [-1.0, 0.5]], dtype=torch.float64),
                           state_bandwidth=0.3, reward_bandwidth=0.2)
_SETS_LIK.set_expert(torch.tensor([[0.0, 0.0], [1.0, 1.0], [0.5, 0.5]], dtype=torch.float64))


@given(st.integers(1, 4), st.integers(0, 5), hnp.arrays(np.float64, st.integers(1, 6), elements=st.floats(0, 3)))
def test_set_log_likelihoods_sum_the_pairs_or_name_the_weights(J, n, values):
    """``set_log_likelihoods`` over random sparse weights: the per-pair sums for ``[J, 3]``, else one ValueError."""
    import scipy.sparse as sp

    dense = np.resize(values, (J, n))
    rewards = torch.tensor([[0.5, 0.5], [-1.0, 0.2]], dtype=torch.float64)
    if n != 3:
        try:
            _SETS_LIK.set_log_likelihoods(rewards, sp.csr_matrix(dense))
        except ValueError as err:
            assert str(err).startswith("weights: got shape")
        else:
            raise AssertionError("a wrong weights shape was accepted")
        return
    out = _SETS_LIK.set_log_likelihoods(rewards, sp.csr_matrix(dense))
    expected = _SETS_LIK.per_pair(None, rewards) @ torch.as_tensor(dense).T
    torch.testing.assert_close(out, expected, rtol=1e-12, atol=1e-9)
