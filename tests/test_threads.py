"""The library never touches torch's thread count (kdbirl.threads explains the MKL trap)."""
import subprocess
import sys
import textwrap

import pytest

SCRIPT = textwrap.dedent("""
    import torch
    from kdbirl.envs import gridworld_model
    from kdbirl.demos import expert_demonstrations
    from kdbirl.methods import Problem
    from kdbirl.planning import greedy_policy, policy_evaluation, value_iteration
    from kdbirl.rewards import LinearReward
    from kdbirl.inference import make_model, prior_distribution, run_mcmc
    from baselines.avril import AVRILMethod

    threads = torch.get_num_threads()
    model = gridworld_model(16)
    family = LinearReward(model)
    reward = family.rewards(torch.tensor([1.0, 1.0], dtype=torch.float64))
    q = value_iteration(model, torch.randn(50, 256, dtype=torch.float64)).q_values
    expert = expert_demonstrations(model, reward, 20, horizon=8, seed=0)
    AVRILMethod({"steps": 20}).fit(Problem(model, family, expert, 8), seed=0, show_progress=False)
    prior = prior_distribution(family)
    run_mcmc(make_model(lambda th: -(th ** 2).sum(-1), prior), num_samples=5, warmup_steps=5, show_progress=False)
    assert torch.get_num_threads() == threads, (torch.get_num_threads(), threads)
    V = policy_evaluation(model, greedy_policy(q), torch.randn(50, 256, dtype=torch.float64))
    A = torch.randn(2, 300, 300, dtype=torch.float64) + 30 * torch.eye(300, dtype=torch.float64)
    b = torch.randn(2, 300, 1, dtype=torch.float64)
    x = torch.linalg.solve(A, b)
    print("residual", float((A @ x - b).abs().max()), bool(torch.isfinite(V).all()))
""")


@pytest.mark.slow
def test_library_calls_leave_threads_and_lapack_intact():
    proc = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "DLASWP" not in proc.stdout + proc.stderr
    _, residual, finite = proc.stdout.split()
    assert float(residual) < 1e-10 and finite == "True"
