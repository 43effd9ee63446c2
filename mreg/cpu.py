"""CPU placement for latency-bound JAX work on small machines.

XLA's CPU runtime spreads one computation over every core the process may use. For the ICP
(a few thousand points, a handful of small kernels per Gauss-Newton step) the hand-offs
between cores cost more than they gain: on this project's 2-core machine one registration
takes ~0.5 ms on one core and ~1 ms on two (experiments/bench_icp.py). XLA sizes its thread
pool from the process's CPU affinity when its CPU backend starts, so restrict the affinity
*before* the first JAX computation of the process (e.g. at the top of a tracking process).
"""

from __future__ import annotations

import os


class CPUPlacementError(RuntimeError):
    """The CPU placement cannot be applied (no affinity API, bad count, or JAX already running)."""


def allowed_cpus():
    """Sorted list of the CPU ids this process may run on."""
    if hasattr(os, "sched_getaffinity"):
        return sorted(os.sched_getaffinity(0))
    return list(range(os.cpu_count() or 1))


def pin_to_cpus(n, check_jax=True, start=0):
    """Restrict this process to ``n`` of its allowed CPUs (from the ``start``-th on); returns the chosen ids.

    Must run before JAX starts its CPU backend (the thread pool is sized then): with
    ``check_jax`` a process whose JAX backend is already initialised is refused.
    """
    if not hasattr(os, "sched_setaffinity"):
        raise CPUPlacementError("CPU affinity is not supported on this platform (Linux only)")
    cpus = allowed_cpus()
    if not (1 <= int(n) and 0 <= int(start) and int(start) + int(n) <= len(cpus)):
        raise CPUPlacementError(f"cannot pin to {n} CPUs from the {start}-th: this process may use {len(cpus)} ({cpus})")
    if check_jax:
        import sys

        if "jax" in sys.modules:
            from jax._src import xla_bridge

            if getattr(xla_bridge, "backends_are_initialized", lambda: False)():
                raise CPUPlacementError("JAX's backend is already running; pin the process before its first "
                                        "JAX computation (XLA sizes its CPU thread pool at start-up)")
    chosen = cpus[int(start): int(start) + int(n)]
    os.sched_setaffinity(0, chosen)
    return chosen
