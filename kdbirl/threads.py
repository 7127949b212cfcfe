"""Torch's thread count: set once per process, by the entry points.

Two measured facts decide this:

- The project's workloads are small tensors (a 16-state MDP, a 2-parameter
  NUTS gradient). On 2 cores torch's intra-op threads cost more in
  synchronisation than they save, and far more when the cores are busy
  (batched value iteration at ``l = 8`` ran 30x slower on 2 threads than on 1).
- In torch 2.13's CPU build, any explicit ``torch.set_num_threads(n)`` with
  ``n >= 2`` (even the current value) breaks MKL's blocked LU: a later
  ``torch.linalg.solve`` on a matrix of a few hundred rows prints "Intel oneMKL
  ERROR: Parameter 6 was incorrect on entry to DLASWP" and returns garbage or
  hangs. Setting one thread is safe.

So library functions never change the thread count (a "restore" to 2 would
trigger the bug), and ``kdbirl run``, the benchmarks and the tests call
:func:`use_single_thread` once at start.
"""
from __future__ import annotations

import torch


def use_single_thread() -> None:
    """Run torch on one intra-op thread for the rest of the process."""
    if torch.get_num_threads() != 1:
        torch.set_num_threads(1)
