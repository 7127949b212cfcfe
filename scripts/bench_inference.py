"""Benchmark of KD-BIRL's posterior inference at the paper's size (Figure 1).

    .venv/bin/python scripts/bench_inference.py [--seeds 3] [--repeats 10]

Problem: 4x4 Gridworld, gamma 0.9, horizon 8, optimal agents, n = 30 expert
pairs, m = 1000 training pairs from K = 100 rewards, h = h' = 0.03, cosine
reward distance, linear reward R(s) = beta . (x, y), uniform prior [-1, 1]^2.

Targets:
  (1) the exact posterior on a 101 x 101 grid in under 1 s (posterior
      evaluation only, given the fitted likelihood; the total with the
      training set is reported too);
  (2) NUTS, 1 chain, 1000 draws after 500 warm-up, at least 20 effective
      samples per second (ESS: the minimum over the two coordinates).

Times of (1) are the minimum over repeats (with the median), the usual filter
for scheduler noise on a shared machine. NUTS runs are whole runs, one per
seed; the verdict uses the median ESS/s over seeds and both betas. A profile
splits the time per gradient into the likelihood, the potential around it
and Pyro's NUTS machinery.
"""
from __future__ import annotations

import argparse
import platform
import statistics
import time
from typing import Callable

import torch
from pyro.infer.mcmc.util import initialize_model
from pyro.ops.integrator import potential_grad

from kdbirl.demos import encode_pairs, expert_demonstrations
from kdbirl.envs import gridworld_model
from kdbirl.inference import direct_potential, grid_posterior, make_model, prior_distribution, run_mcmc
from kdbirl.pipeline import KDBIRL, KDBIRLSettings
from kdbirl.rewards import LinearReward
from kdbirl.threads import use_single_thread

# ---------------------------------------------------------------- seeding and the problem
EXPERT_SEED, TRAINING_SEED = 100, 0
BETAS = ((-1.0, 1.0), (1.0, 1.0))
GRID_TARGET_S, ESS_PER_S_TARGET = 1.0, 20.0


def figure1(beta: tuple[float, float]):
    """``(kd, expert, log_likelihood)`` with the likelihood fitted and the expert set cached."""
    model = gridworld_model(4, gamma=0.9)
    family = LinearReward(model)
    reward = family.rewards(torch.tensor(beta, dtype=torch.float64))
    expert = expert_demonstrations(model, reward, 30, horizon=8, seed=EXPERT_SEED)
    kd = KDBIRL(model, family, training_rewards=100, training_pairs=1000, horizon=8)
    lik = kd.fit_likelihood(seed=TRAINING_SEED, show_progress=False)
    lik.set_expert(encode_pairs(model, expert.states, expert.actions))
    return kd, expert, lambda theta: lik(None, theta)


def timeit(fn: Callable[[], object], repeats: int, warmup: int = 1) -> tuple[float, float]:
    """(min, median) seconds per call."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times), statistics.median(times)


def verdict(ok: bool) -> str:
    return "PASS" if ok else "FAIL"


# ---------------------------------------------------------------- (1) grid


def bench_grid(repeats: int) -> bool:
    kd, expert, log_likelihood = figure1(BETAS[0])
    best, med = timeit(lambda: grid_posterior(log_likelihood, kd.family, resolution=101), repeats)
    print(f"grid posterior, 101 x 101 = 10201 points, posterior only:      min {best:.4f} s, median {med:.4f} s "
          f"(target < {GRID_TARGET_S:.0f} s) {verdict(best < GRID_TARGET_S)}")

    def total():
        fresh = KDBIRL(kd.model, kd.family, training_rewards=100, training_pairs=1000, horizon=8, inference="grid")
        fresh.fit(expert, seed=TRAINING_SEED, show_progress=False)

    best_t, med_t = timeit(total, max(3, repeats // 3))
    print(f"grid posterior with training set (K solves, rollouts, CKDE fit): min {best_t:.4f} s, median {med_t:.4f} s")
    return best < GRID_TARGET_S


# ---------------------------------------------------------------- (2) NUTS


def nuts_row(label: str, result) -> tuple[str, float]:
    d = result.diagnostics
    ess_per_second = d["ess_bulk_min"] / result.seconds
    return (f"  {label:<34} {result.seconds:6.1f} s  ESS min {d['ess_bulk_min']:6.1f}  ESS/s {ess_per_second:5.1f}  "
            f"grads/draw {d['gradients_per_sample']:5.1f}  ms/grad {1e3 * d['seconds_per_gradient']:.3f}  "
            f"div {d['divergences']:4d}  accept {d['accept_prob']:.2f}  R-hat {d['r_hat_max']:.3f}",
            ess_per_second)


def bench_nuts(seeds: int) -> bool:
    s = KDBIRLSettings()
    settings = dict(num_samples=1000, warmup_steps=500, target_accept_prob=s.target_accept_prob,
                    full_mass=s.full_mass, init_strategy=s.init_strategy, max_tree_depth=s.max_tree_depth)
    print(f"NUTS, 1 chain, 1000 draws after 500 warm-up, pipeline defaults "
          f"(full_mass={s.full_mass}, target_accept_prob={s.target_accept_prob}, direct potential, 1 thread):")
    rates = []
    for beta in BETAS:
        kd, _, log_likelihood = figure1(beta)
        model = make_model(log_likelihood, prior_distribution(kd.family))
        for seed in range(seeds):
            row, rate = nuts_row(f"beta={list(beta)} seed {seed}", run_mcmc(model, seed=seed, show_progress=False,
                                                                             **settings))
            print(row, flush=True)
            rates.append(rate)
    median = statistics.median(torch.tensor(rates).nan_to_num(0.0).tolist())
    print(f"NUTS effective samples per second: median {median:.1f} over {len(rates)} runs, "
          f"min {min(rates):.1f}, max {max(rates):.1f} (target >= {ESS_PER_S_TARGET:.0f}) "
          f"{verdict(median >= ESS_PER_S_TARGET)}")
    print("the lead's configuration (Pyro's traced potential, diagonal mass, torch's default threads), same seeds:")
    kd, _, log_likelihood = figure1(BETAS[0])
    model = make_model(log_likelihood, prior_distribution(kd.family))
    for seed in range(min(seeds, 2)):
        row, _ = nuts_row(f"beta={list(BETAS[0])} seed {seed}", run_mcmc(
            model, potential="pyro", full_mass=False, num_samples=1000, warmup_steps=500,
            seed=seed, show_progress=False))
        print(row, flush=True)
    return median >= ESS_PER_S_TARGET


# ---------------------------------------------------------------- profile


def profile(repeats: int) -> None:
    kd, _, log_likelihood = figure1(BETAS[0])
    model = make_model(log_likelihood, prior_distribution(kd.family))
    init, pyro_potential, transforms, _ = initialize_model(model)
    _, jit_potential, _, _ = initialize_model(model, jit_compile=True, skip_jit_warnings=True)
    direct = direct_potential(model, transforms["theta"])
    theta = torch.tensor([-0.3, 0.5], dtype=torch.float64, requires_grad=True)
    calls = 300

    def per_call(fn: Callable[[], object]) -> float:
        return timeit(lambda: [fn() for _ in range(calls)], repeats)[0] / calls * 1e3

    def gradient_of(potential):
        return lambda: potential_grad(potential, {"theta": init["theta"].clone()})

    use_single_thread()
    rows = [
        ("CKDE likelihood alone, value + gradient", per_call(
            lambda: torch.autograd.grad(log_likelihood(theta), theta))),
        ("direct potential (box form), value + gradient", per_call(gradient_of(direct))),
        ("Pyro's traced potential, value + gradient", per_call(gradient_of(pyro_potential))),
        ("Pyro's traced potential under JIT", per_call(gradient_of(jit_potential))),
    ]
    print("profile, ms per gradient at the paper size (1 thread, min over repeats of 300 calls):")
    for name, ms in rows:
        print(f"  {name:<50} {ms:.3f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3, help="NUTS runs per beta")
    parser.add_argument("--repeats", type=int, default=10, help="repeats of each timed call")
    args = parser.parse_args()
    print(f"torch {torch.__version__}, {platform.machine()}, {torch.get_num_threads()} torch threads "
          f"(NUTS runs use 1), Figure 1 problem (n=30, K=100, m=1000, h=h'=0.03, cosine)")
    ok_grid = bench_grid(args.repeats)
    profile(args.repeats)
    ok_nuts = bench_nuts(args.seeds)
    print(f"targets: grid {verdict(ok_grid)}, NUTS ESS/s {verdict(ok_nuts)}")


if __name__ == "__main__":
    main()
