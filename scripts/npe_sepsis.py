"""Why NPE is worse than a uniform policy on ICU-Sepsis synthetic (docs/tuning.md, "ICU-Sepsis synthetic").

Fits NPE (``--settings``, JSON; default the method's defaults) on ``configs/sepsis-dev-peers.yaml``'s
dev truths and prints per truth: the summary NPE used, the simulations, training epochs and CPU seconds of the fit, the nEVD of
the posterior mean, the cosine of the posterior mean's weights to the truth's, the posterior mean's
norm against the truth's, and the posterior's sd per weight against the prior's (0.577 for the
box [-1, 1]): how far the flow moved from the prior.

``PYTHONPATH=$PWD python scripts/npe_sepsis.py [--seeds 1300 1301 1302] [--settings '{"simulations": 1000}']``
(needs kdbirl[sbi] and kdbirl[sepsis]; single-threaded).
"""
from __future__ import annotations

import argparse
import json
import time

import torch

from kdbirl.threads import use_single_thread


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="configs/sepsis-dev-peers.yaml")
    p.add_argument("--seeds", type=int, nargs="+", default=[1300, 1301, 1302])
    p.add_argument("--settings", default="{}", help="NPE settings, JSON")
    args = p.parse_args()
    use_single_thread()

    from kdbirl.config import load_config
    from kdbirl.harness import make_problem, run_inputs
    from kdbirl.methods import get_method
    from kdbirl.metrics import normalized_evd

    cfg = load_config(args.config)
    settings = json.loads(args.settings)
    print(f"# npe {settings}")
    print("| truth | summary | simulations | epochs | CPU s | nEVD | cos(w) | norm mean / truth | posterior sd per weight |")
    print("|---|---|---|---|---|---|---|---|---|")
    for seed in args.seeds:
        inputs = run_inputs(cfg, seed)
        problem, _ = make_problem(cfg, inputs.model, inputs.family, inputs.reward, seed)
        c0 = time.process_time()
        post = get_method("npe")(settings).fit(problem, seed=seed, show_progress=False)
        cpu = time.process_time() - c0
        w = inputs.true_params.to(torch.float64)
        mean = post.mean_params.to(torch.float64)
        sd = post.param_samples.to(torch.float64).std(0)
        d = post.diagnostics or {}
        print(f"| {seed} | {d.get('summary')} | {d.get('simulations')} | {d.get('epochs')} | {cpu:.1f} | "
              f"{float(normalized_evd(inputs.model, inputs.reward, post.mean_reward)):.3f} | "
              f"{float(torch.nn.functional.cosine_similarity(mean, w, dim=0)):.2f} | "
              f"{float(mean.norm()):.2f} / {float(w.norm()):.2f} | "
              f"{', '.join(f'{x:.2f}' for x in sd.tolist())} |", flush=True)


if __name__ == "__main__":
    main()
