"""Tempering by simulation: recovers a known overconfidence factor; KD-BIRL's default uses it."""
import math

import pytest
import torch

from kdbirl import LinearReward
from kdbirl.envs import gridworld_model
from kdbirl.pipeline import KDBIRL
from kdbirl.likelihood.tempering import TAU_GRID, Tempering, choose_tau, credible_levels, prior_design, simulate_experts


def gaussian_location(scale: float, seed: int, J: int = 300, P: int = 800):
    """theta ~ U(-3, 3), ybar ~ N(theta, 0.3^2); the pseudo log-likelihood is
    ``scale`` times the true one, so the calibrated power is ``1 / scale``."""
    g = torch.Generator().manual_seed(seed)
    truth = -3 + 6 * torch.rand(J, dtype=torch.float64, generator=g)
    ybar = truth + 0.3 * torch.randn(J, dtype=torch.float64, generator=g)
    design = -3 + 6 * torch.rand(P, dtype=torch.float64, generator=g)

    def loglik(theta):
        return -scale * (theta - ybar[:, None]) ** 2 / (2 * 0.09)

    return loglik(design[None, :]), loglik(truth[:, None])[:, 0]


@pytest.mark.parametrize("scale", [1.0, 5.0, 0.25])
def test_choose_tau_recovers_a_known_overconfidence_factor(scale):
    design_ll, truth_ll = gaussian_location(scale, seed=int(scale * 10))
    tau, errors = choose_tau(design_ll, truth_ll)
    assert abs(math.log(tau * scale)) < math.log(1.5)
    assert float(errors.min()) < 0.04


@pytest.mark.parametrize("scale", [1.0, 5.0, 0.25])
def test_the_flat_prior_search_equals_the_general_one(scale):
    """A flat prior takes a precomputed search; a zero log prior takes the general path: same errors, same tau."""
    design_ll, truth_ll = gaussian_location(scale, seed=int(scale * 10) + 1)
    tau, errors = choose_tau(design_ll, truth_ll)
    zero = torch.zeros_like(design_ll[0])
    tau_general, errors_general = choose_tau(design_ll, truth_ll, design_logprior=zero,
                                             truth_logprior=torch.zeros_like(truth_ll))
    assert tau == tau_general
    finite = torch.isfinite(errors)
    assert torch.equal(finite, torch.isfinite(errors_general)) and int(finite.sum()) >= 21
    torch.testing.assert_close(errors[finite], errors_general[finite], rtol=1e-12, atol=1e-12)


def test_plain_likelihood_of_an_overconfident_model_undercovers():
    design_ll, truth_ll = gaussian_location(5.0, seed=3)
    u, ess = credible_levels(1.0, design_ll, truth_ll)
    assert float((u <= 0.9).double().mean()) < 0.6
    u, _ = credible_levels(0.2, design_ll, truth_ll)
    assert abs(float((u <= 0.9).double().mean()) - 0.9) < 0.05
    assert float(ess.min()) > 3  # the design still resolves the narrow plain posterior


def test_prior_design_fills_the_box_and_is_seeded():
    family = LinearReward(gridworld_model(3), low=[-1.0, 0.0], high=[1.0, 2.0])
    a = prior_design(family, 1024, seed=1)
    assert torch.equal(a, prior_design(family, 1024, seed=1))
    assert (a[:, 0] >= -1).all() and (a[:, 1] <= 2).all()
    assert a.mean(0).tolist() == pytest.approx([0.0, 1.0], abs=0.02)


def test_simulated_experts_follow_the_expert_protocol():
    model = gridworld_model(4)
    family = LinearReward(model)
    rewards = family.rewards(torch.tensor([[1.0, 1.0], [-1.0, -1.0]], dtype=torch.float64))
    pairs, owner = simulate_experts(model, rewards, 10, horizon=8, agent="optimal", alpha=1.0,
                                    generator=torch.Generator().manual_seed(0))
    assert owner.tolist() == [0] * 10 + [1] * 10
    # optimal agents never move away from their corner: (3, 3) for beta = (1, 1), (0, 0) for (-1, -1)
    moves = model.action_moves[pairs.actions]
    assert (moves[:10] >= 0).all() and (moves[10:] <= 0).all()
    assert len(set(pairs.trajectory_ids[:10].tolist())) == 2  # ceil(10 / 8) trajectories per reward


def test_default_kdbirl_is_tempered_and_the_paper_setting_is_one_option_away(fig1_expert):
    model, family, expert = fig1_expert
    kd = KDBIRL(model, family, horizon=8, inference="grid", calibration_sims=60, calibration_points=1024)
    post = kd.fit(expert, seed=0, show_progress=False)
    assert isinstance(kd.tempering, Tempering) and kd.tempering.expert_pairs == 30
    assert kd.tempering.tau < 0.5  # the plain CKDE is overconfident on this problem
    assert kd.tempering.coverage_error < kd.tempering.coverage_error_plain
    assert post.diagnostics["tau"] == kd.tempering.tau
    assert kd.repeats == "once"  # the optimal agent's default; the paper's CKDE counts every pair
    plain = KDBIRL(model, family, horizon=8, inference="grid", calibration="none", repeats="count").fit(
        expert, seed=0, show_progress=False)
    assert plain.diagnostics["tau"] == 1.0
    # tempering widens the posterior, it does not move its centre much
    assert float(post.std_reward.mean()) > 1.5 * float(plain.std_reward.mean())
    cos = torch.nn.functional.cosine_similarity(post.mean_params, plain.mean_params, dim=0)
    assert float(cos) > 0.95


def test_tempering_is_seeded_and_recalibrated_for_a_new_expert_size(fig1_expert):
    model, family, expert = fig1_expert
    kd = KDBIRL(model, family, horizon=8, inference="grid", calibration_sims=40, calibration_points=512)
    kd.fit_likelihood(seed=1, show_progress=False, expert_pairs=30)
    first = kd.tempering
    again = KDBIRL(model, family, horizon=8, inference="grid", calibration_sims=40, calibration_points=512)
    again.fit_likelihood(seed=1, show_progress=False, expert_pairs=30)
    assert first == again.tempering
    kd.fit(expert.subset(slice(0, 12)), seed=1, show_progress=False)
    assert kd.tempering.expert_pairs == 12


def test_tau_grid_spans_tempering_and_sharpening():
    assert TAU_GRID[0] == pytest.approx(1e-3) and TAU_GRID[-1] == pytest.approx(10.0)
    assert any(abs(t - 1.0) < 1e-12 for t in TAU_GRID)


def test_tempering_is_saved_and_loaded_with_the_likelihood_and_reused(fig1_expert, tmp_path, monkeypatch):
    from kdbirl.likelihood import CKDELikelihood

    model, family, expert = fig1_expert
    kd = KDBIRL(model, family, horizon=8, inference="grid", calibration_sims=30, calibration_points=256)
    kd.fit_likelihood(seed=2, show_progress=False, expert_pairs=30)
    kd.likelihood.save(tmp_path / "lik.safetensors")
    loaded = CKDELikelihood.load(tmp_path / "lik.safetensors")
    assert loaded.tempering == {30: kd.tempering}
    fresh = KDBIRL(model, family, horizon=8, inference="grid", calibration_sims=30, calibration_points=256)
    fresh.likelihood = loaded
    monkeypatch.setattr(KDBIRL, "calibrate", lambda *a, **k: pytest.fail("recalibrated a cached n"))
    post = fresh.fit(expert, seed=2, show_progress=False)
    assert post.diagnostics["tau"] == kd.tempering.tau


def test_malformed_tempering_record_in_a_file_is_a_value_error():
    with pytest.raises(ValueError, match="tempering"):
        Tempering.from_dict({"tau": 0.1})


def test_the_flat_prior_search_gives_credible_levels_to_rounding():
    """The flat-prior search sums by batched products over row blocks: credible_levels to rounding."""
    from kdbirl.likelihood.tempering import FlatPriorLevels

    design_ll, truth_ll = gaussian_location(3.0, seed=5)
    truth_ll[:5] = design_ll[:5, 0]  # truths level with a design point: half its mass counts
    levels = FlatPriorLevels(design_ll, truth_ll)
    assert levels.has_equal
    for tau in (0.01, 0.3, 1.0, 4.0, 1e4):  # 1e4: the clamp at e^-600 applies
        u, ess = levels(tau, with_ess=True)
        u_ref, ess_ref = credible_levels(tau, design_ll, truth_ll)
        torch.testing.assert_close(u, u_ref, rtol=0.0, atol=1e-13)
        torch.testing.assert_close(ess, ess_ref, rtol=1e-12, atol=0.0)
        assert levels(tau)[1] is None
    no_ties = FlatPriorLevels(design_ll, design_ll[:, 0] + 0.5)
    assert not no_ties.has_equal
    torch.testing.assert_close(no_ties(0.3)[0], credible_levels(0.3, design_ll, design_ll[:, 0] + 0.5)[0],
                               rtol=0.0, atol=1e-13)


class _MaskedSumLevels:
    """The flat-prior levels as first written (full weights, then three masked sums): the reference."""

    def __init__(self, design_loglik, truth_loglik):
        self.centered = design_loglik - design_loglik.max(1, keepdim=True).values
        self.above = (design_loglik > truth_loglik[:, None]).double()
        self.equal = (design_loglik == truth_loglik[:, None]).double()

    def __call__(self, tau, with_ess=False):
        w = (tau * self.centered).clamp_(min=-600.0).exp_()
        total = w.sum(1)
        ess = total.pow(2) / w.pow(2).sum(1) if with_ess else None
        return (w * self.above).sum(1) / total + 0.5 * (w * self.equal).sum(1) / total, ess


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_fast_calibration_chooses_the_reference_tau(fig1_expert, monkeypatch, seed):
    """Figure 1 problem, fixed seeds: the same tau and coverages as the masked-sum search, ESS to rounding."""
    import kdbirl.likelihood.tempering as tempering

    model, family, _ = fig1_expert
    kd = KDBIRL(model, family, horizon=8, inference="grid", training_rewards=40, training_pairs=400)
    kd.fit_likelihood(seed=seed, show_progress=False)
    options = dict(expert_pairs=30, horizon=8, simulations=80, design_points=1024, seed=seed)
    fast = tempering.calibrate_tempering(kd.likelihood, model, family, **options)
    monkeypatch.setattr(tempering, "FlatPriorLevels", _MaskedSumLevels)
    reference = tempering.calibrate_tempering(kd.likelihood, model, family, **options)
    assert fast.tau == reference.tau
    assert fast.coverage_90 == reference.coverage_90 and fast.coverage_90_plain == reference.coverage_90_plain
    assert fast.coverage_error == pytest.approx(reference.coverage_error, abs=1e-12)
    assert fast.coverage_error_plain == pytest.approx(reference.coverage_error_plain, abs=1e-12)
    assert fast.min_design_ess == pytest.approx(reference.min_design_ess, rel=1e-9)


def test_tau_is_the_same_with_the_state_kernel_from_its_definition(fig1_expert):
    """The state kernel's layout and chunking are a speedup: the calibrated power is unchanged."""
    from kdbirl.likelihood.tempering import calibrate_tempering

    model, family, expert = fig1_expert
    kd = KDBIRL(model, family, horizon=8, inference="grid")
    kd.fit_likelihood(seed=4, show_progress=False)
    lik = kd.likelihood
    options = dict(expert_pairs=30, horizon=8, simulations=60, design_points=1024, seed=4)
    library = calibrate_tempering(lik, model, family, **options)
    train, coef = lik.train_unique_inputs, -0.5 / lik.state_bandwidth

    def direct(x):  # G from its definition, and the log n_k row
        log_terms = coef * torch.cdist(x, train).pow(2)[:, lik.pair_input_index] + lik.pair_counts.double().log()
        G = torch.stack([torch.logsumexp(log_terms[:, lik.pair_reward_index == k], dim=1)
                         for k in range(lik.num_training_rewards)], dim=1)
        n_k = torch.bincount(lik.pair_reward_index, weights=lik.pair_counts.double())
        return torch.cat([G, n_k.log()[None]])

    lik._state_log_kernel = direct  # this instance only
    reference = calibrate_tempering(lik, model, family, **options)
    assert reference.tau == library.tau
    assert reference.coverage_90 == library.coverage_90
    assert reference.min_design_ess == pytest.approx(library.min_design_ess, rel=1e-9)
