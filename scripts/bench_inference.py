"""Benchmark of KD-BIRL's posterior inference at the paper's size (Figure 1).

    .venv/bin/python scripts/bench_inference.py [--seeds 3] [--repeats 10] [--only population]

Problem: 4x4 Gridworld, gamma 0.9, horizon 8, optimal agents, n = 30 expert
pairs, m = 1000 training pairs from K = 100 rewards, h = h' = 0.03, cosine
reward distance, linear reward R(s) = beta . (x, y), uniform prior [-1, 1]^2.

Targets:
  (1) the exact posterior on a 101 x 101 grid in under 1 s (posterior
      evaluation only, given the fitted likelihood; the total with the
      training set is reported too);
  (2) NUTS, 1 chain, 1000 draws after 500 warm-up, at least 20 effective
      samples per second (ESS: the minimum over the two coordinates).

  (3) issue 11, population samplers against Pyro NUTS in the same run:
      ChEES-HMC >= 500 effective samples per second on Figure 1 and >= 20x
      NUTS; on the nonparametric 4x4 goal reward (d = 16) ChEES and SMC
      >= 10x NUTS with the posterior mean's argmax at the target; SMC's
      log Z within 0.1 nats of the exact grid's log evidence on Figure 1
      and its wall time for 1000 particles under 2 s. SMC runs with the
      pipeline's moves (random walk) and, for comparison, with HMC moves.

The Figure 1 comparison runs on two posteriors: KD-BIRL's default (the
likelihood tempered by its calibrated power, ``calibration: tempering``), for
which the targets count, and the paper's plain one (``calibration: none``),
reported beside it. The goal reward runs on KD-BIRL's defaults (tempered).

ESS is the bulk ESS of the worst coordinate (kdbirl.diagnostics) over the
whole run's wall time, warm-up included. Each row also gives the process's CPU
seconds and ESS per CPU-second: on a shared machine other jobs inflate wall
times unevenly, and CPU time is what a quiet machine's wall time would be. The
load average is printed at the start and the end. SMC has no chains: its ESS is the
importance-sampling ESS of its last reweighting (before the final
resample-and-move), a conservative count of its independent draws.

Times of (1) are the minimum over repeats (with the median), the usual filter
for scheduler noise on a shared machine. NUTS runs are whole runs, one per
seed; the verdict uses the median ESS/s over seeds and both betas. A profile
splits the time per gradient into the likelihood, the potential around it
and Pyro's NUTS machinery.
"""
from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from dataclasses import dataclass
from typing import Any, Callable

import torch
from pyro.infer.mcmc.util import initialize_model
from pyro.ops.integrator import potential_grad

from kdbirl.demos import encode_pairs, expert_demonstrations
from kdbirl.envs import gridworld_model, state_index
from kdbirl.inference import direct_potential, grid_posterior, make_model, prior_distribution, run_mcmc
from kdbirl.pipeline import KDBIRL, KDBIRLSettings
from kdbirl.rewards import LinearReward, NonparametricReward
from kdbirl.samplers import sample_chees, sample_smc
from kdbirl.threads import use_single_thread

# ---------------------------------------------------------------- seeding and the problem
EXPERT_SEED, TRAINING_SEED = 100, 0
BETAS = ((-1.0, 1.0), (1.0, 1.0))
GRID_TARGET_S, ESS_PER_S_TARGET = 1.0, 20.0
CHEES_ESS_PER_S, CHEES_VS_NUTS, GOAL_VS_NUTS, LOG_Z_TOL, SMC_SECONDS = 500.0, 20.0, 10.0, 0.1, 2.0


def figure1(beta: tuple[float, float], calibration: str = "none"):
    """``(kd, expert, log_likelihood)`` with the likelihood fitted and the expert set cached.

    ``calibration``: ``"none"`` is the paper's plain CKDE posterior, ``"tempering"``
    KD-BIRL's default (the likelihood raised to the calibrated power ``kd.tau``).
    ``log_likelihood`` is the pipeline's own (:meth:`KDBIRL.log_likelihood`).
    """
    model = gridworld_model(4, gamma=0.9)
    family = LinearReward(model)
    reward = family.rewards(torch.tensor(beta, dtype=torch.float64))
    expert = expert_demonstrations(model, reward, 30, horizon=8, seed=EXPERT_SEED)
    kd = KDBIRL(model, family, training_rewards=100, training_pairs=1000, horizon=8, calibration=calibration)
    lik = kd.fit_likelihood(seed=TRAINING_SEED, show_progress=False,
                            expert_pairs=len(expert) if calibration != "none" else None)
    lik.set_expert(encode_pairs(model, expert.states, expert.actions))
    return kd, expert, kd.log_likelihood()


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
        fresh = KDBIRL(kd.model, kd.family, training_rewards=100, training_pairs=1000, horizon=8, inference="grid",
                       calibration="none")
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
    settings = dict(num_samples=1000, warmup_steps=500, target_accept_prob=s.sampler("target_accept_prob"),
                    full_mass=s.full_mass, init_strategy=s.init_strategy, max_tree_depth=s.max_tree_depth)
    print(f"NUTS, 1 chain, 1000 draws after 500 warm-up, pipeline defaults "
          f"(full_mass={s.full_mass}, target_accept_prob={s.sampler('target_accept_prob')}, direct potential, 1 thread):")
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


# ---------------------------------------------------------------- (3) population samplers


@dataclass(frozen=True)
class SamplerRun:
    """One sampler run: its result, its ESS (worst coordinate) and the CPU seconds this process spent."""

    result: Any
    ess: float
    cpu_seconds: float

    @property
    def ess_per_second(self) -> float:
        """Over wall time, warm-up included (the targets' measure)."""
        return self.ess / self.result.seconds

    @property
    def ess_per_cpu_second(self) -> float:
        """Over this process's CPU time: what a quiet machine would give as wall time."""
        return self.ess / self.cpu_seconds


def population_row(label: str, run: SamplerRun) -> str:
    d = run.result.diagnostics
    extra = (f"R-hat {d['r_hat_max']:.3f}  nested {d['r_hat_nested_max']:.3f}  eps {d['step_size']:.3g}  "
             f"T {d['trajectory_length']:.2f}  div {d['divergences']}" if "r_hat_nested_max" in d else
             f"stages {d['num_stages']}  log Z {d['log_evidence']:.3f}" if "log_evidence" in d else
             f"R-hat {d['r_hat_max']:.3f}  div {d['divergences']}")
    return (f"  {label:<30} {run.result.seconds:6.2f} s (cpu {run.cpu_seconds:6.2f})  ESS {run.ess:7.1f}  "
            f"ESS/s {run.ess_per_second:7.1f} (per cpu-s {run.ess_per_cpu_second:7.1f})  "
            f"grads {d.get('gradient_evaluations', 0):8d}  accept {d['accept_prob']:.2f}  {extra}")


def timed(sampler: Callable[..., Any], ess_key: str, *args: Any, **kwargs: Any) -> SamplerRun:
    t0 = time.process_time()
    result = sampler(*args, **kwargs)
    return SamplerRun(result, float(result.diagnostics[ess_key]), time.process_time() - t0)


def run_three(log_likelihood, prior, seed: int, nuts_settings: dict, chees_settings: dict,
              smc_settings: dict) -> dict[str, SamplerRun]:
    """NUTS, ChEES and SMC (with its random-walk and with HMC moves) on one problem, one seed, back to back."""
    hmc_moves = dict(smc_settings, kernel="hmc", num_mcmc_steps=5)
    return {
        "NUTS": timed(run_mcmc, "ess_bulk_min", make_model(log_likelihood, prior), seed=seed, show_progress=False,
                      **nuts_settings),
        "ChEES": timed(sample_chees, "ess_bulk_min", log_likelihood, prior, seed=seed, show_progress=False,
                       **chees_settings),
        "SMC": timed(sample_smc, "ess_final", log_likelihood, prior, seed=seed, show_progress=False, **smc_settings),
        "SMC, HMC moves": timed(sample_smc, "ess_final", log_likelihood, prior, seed=seed, show_progress=False,
                                **hmc_moves),
    }


def sampler_defaults(inference: str) -> dict:
    s = KDBIRLSettings(inference=inference)
    common = dict(num_samples=s.sampler("num_samples"))
    if inference == "nuts":
        return dict(common, warmup_steps=s.sampler("warmup_steps"), target_accept_prob=s.sampler("target_accept_prob"),
                    full_mass=s.full_mass, init_strategy=s.init_strategy, max_tree_depth=s.max_tree_depth)
    if inference == "chees":
        return dict(common, warmup_steps=s.sampler("warmup_steps"), num_chains=s.sampler("num_chains"),
                    target_accept=s.sampler("target_accept_prob"), dense_mass=s.full_mass)
    return dict(num_particles=common["num_samples"], target_ess=s.smc_target_ess, kernel=s.smc_kernel,
                num_mcmc_steps=s.smc_mcmc_steps)


def summarize(rows: list[dict[str, SamplerRun]], cpu: bool = False) -> dict[str, float]:
    """Median ESS/s per sampler over ``rows`` (over wall time, or ``cpu`` seconds)."""
    return {name: statistics.median(r[name].ess_per_cpu_second if cpu else r[name].ess_per_second for r in rows)
            for name in rows[0]}


POSTERIORS = (("tempering", "default (tempered)"), ("none", "paper (plain)"))
"""The Figure 1 posteriors compared: KD-BIRL's default (``calibration: tempering``) and the paper's."""


def bench_population(seeds: int) -> dict[str, bool]:
    nuts_s, chees_s, smc_s = sampler_defaults("nuts"), sampler_defaults("chees"), sampler_defaults("smc")
    print(f"population samplers, pipeline defaults: NUTS {nuts_s}\n  ChEES {chees_s}\n  SMC {smc_s}")
    ok: dict[str, bool] = {}
    for calibration, name in POSTERIORS:
        rows, log_z_errors, smc_seconds = [], [], []
        for beta in BETAS:
            kd, _, log_likelihood = figure1(beta, calibration)
            prior = prior_distribution(kd.family)
            exact = grid_posterior(log_likelihood, kd.family, resolution=401).log_evidence
            print(f"Figure 1, {name} posterior, tau {kd.tau:.4f}, beta={list(beta)}: exact log evidence "
                  f"(401 x 401 grid) {exact:.4f}")
            for seed in range(seeds):
                row = run_three(log_likelihood, prior, seed, nuts_s, chees_s, smc_s)
                for sampler, run in row.items():
                    print(population_row(f"{sampler} seed {seed}", run), flush=True)
                log_z_errors.append(abs(row["SMC"].result.diagnostics["log_evidence"] - exact))
                smc_seconds.append(row["SMC"].result.seconds)
                rows.append(row)
        fig1, fig1_cpu = summarize(rows), summarize(rows, cpu=True)
        tag = "" if calibration == "tempering" else "_plain"  # the targets count for the default a user gets
        checks = {f"chees_ess_per_s{tag}": fig1["ChEES"] >= CHEES_ESS_PER_S,
                  f"chees_vs_nuts{tag}": fig1["ChEES"] >= CHEES_VS_NUTS * fig1["NUTS"],
                  f"smc_log_z{tag}": max(log_z_errors) <= LOG_Z_TOL, f"smc_seconds{tag}": max(smc_seconds) < SMC_SECONDS}
        ok.update(checks)
        v = list(checks.values())
        print(f"Figure 1 {name}, median ESS/s over {len(rows)} runs: "
              + ", ".join(f"{k} {x:.1f}" for k, x in fig1.items())
              + "; per CPU-second: " + ", ".join(f"{k} {x:.1f}" for k, x in fig1_cpu.items()))
        print(f"  ChEES {fig1['ChEES']:.1f} ESS/s (target >= {CHEES_ESS_PER_S:.0f}) {verdict(v[0])}; "
              f"ChEES / NUTS {fig1['ChEES'] / fig1['NUTS']:.1f}x (target >= {CHEES_VS_NUTS:.0f}x) "
              f"{verdict(v[1])}; SMC / NUTS {fig1['SMC'] / fig1['NUTS']:.1f}x")
        print(f"  SMC |log Z - exact| max {max(log_z_errors):.3f} (target <= {LOG_Z_TOL}) {verdict(v[2])}; "
              f"SMC wall time max {max(smc_seconds):.2f} s for 1000 particles (target < {SMC_SECONDS:.0f} s) "
              f"{verdict(v[3])}")
    ok.update(bench_goal(seeds, nuts_s, chees_s, smc_s))
    return ok


def goal_problem(seed: int):
    """The nonparametric 4x4 goal reward (Figure 3): ``(family, log_likelihood, target state)``."""
    model = gridworld_model(4, gamma=0.9)
    family = NonparametricReward(model.n_states)
    target = state_index(3, 3, 4)
    reward = torch.zeros(model.n_states, dtype=torch.float64)
    reward[target] = 1.0
    expert = expert_demonstrations(model, reward, 30, horizon=8, seed=seed)
    kd = KDBIRL(model, family, horizon=8)  # KD-BIRL's defaults: K = 1000, m = 10000, h' = 0.4, tempered
    lik = kd.fit_likelihood(seed=seed, show_progress=False, expert_pairs=len(expert))
    lik.set_expert(encode_pairs(model, expert.states, expert.actions))
    return family, kd.log_likelihood(), target


def bench_goal(seeds: int, nuts_s: dict, chees_s: dict, smc_s: dict) -> dict[str, bool]:
    print("nonparametric 4x4 goal reward (d = 16, K = 1000, m = 10000, h' = 0.4, tempered as by default), "
          "seed s draws the data and the sampler:")
    rows, right = [], {"NUTS": 0, "ChEES": 0, "SMC": 0, "SMC, HMC moves": 0}
    for seed in range(seeds):
        family, log_likelihood, target = goal_problem(seed)
        row = run_three(log_likelihood, prior_distribution(family), seed, nuts_s, chees_s, smc_s)
        for name, run in row.items():
            mean = family.rewards(run.result.samples.reshape(-1, family.dim)).mean(0)
            hit = int(mean.argmax()) == target
            right[name] += hit
            print(population_row(f"{name} seed {seed}", run) + f"  argmax at target: {hit}", flush=True)
        rows.append(row)
    goal = summarize(rows)
    ok = {"goal_chees": goal["ChEES"] >= GOAL_VS_NUTS * goal["NUTS"] and right["ChEES"] == seeds,
          "goal_smc": goal["SMC"] >= GOAL_VS_NUTS * goal["NUTS"] and right["SMC"] == seeds}
    print(f"goal reward median ESS/s: " + ", ".join(f"{k} {v:.1f}" for k, v in goal.items())
          + f"; argmax right: {right}")
    print(f"  ChEES / NUTS {goal['ChEES'] / goal['NUTS']:.1f}x, SMC / NUTS {goal['SMC'] / goal['NUTS']:.1f}x "
          f"(target >= {GOAL_VS_NUTS:.0f}x, argmax right every seed): ChEES {verdict(ok['goal_chees'])}, "
          f"SMC {verdict(ok['goal_smc'])}")
    return ok


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3, help="sampler runs per problem")
    parser.add_argument("--repeats", type=int, default=10, help="repeats of each timed call")
    parser.add_argument("--only", choices=("all", "population"), default="all",
                        help="'population': only the NUTS / ChEES / SMC comparison of issue 11")
    args = parser.parse_args()
    use_single_thread()
    print(f"torch {torch.__version__}, {platform.machine()}, {torch.get_num_threads()} torch thread, "
          f"Figure 1 problem (n=30, K=100, m=1000, h=h'=0.03, cosine); load average "
          + " ".join(f"{x:.1f}" for x in os.getloadavg()))
    if args.only == "all":
        ok_grid = bench_grid(args.repeats)
        profile(args.repeats)
        ok_nuts = bench_nuts(args.seeds)
        print(f"targets: grid {verdict(ok_grid)}, NUTS ESS/s {verdict(ok_nuts)}")
    ok = bench_population(args.seeds)
    print("issue 11 targets: " + ", ".join(f"{k} {verdict(v)}" for k, v in ok.items()))
    print("load average at the end " + " ".join(f"{x:.1f}" for x in os.getloadavg()))


if __name__ == "__main__":
    main()
