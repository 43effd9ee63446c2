"""Where dataset sessions run: in this process, on local worker processes, or on a Ray cluster.

``run_sessions(simulate, store, jobs, executor=..., workers=...)`` calls ``simulate(*job)``
for every job and hands each result to ``store(result)`` in this process, as results arrive
(in completion order). ``simulate`` returns what ``store`` needs (the session's records and
statistics), so a Ray worker on another machine never writes to this machine's disk.

- ``"local"``: ``workers`` spawned processes (1: in-process, no pool);
- ``"ray"``: Ray tasks. ``ray.init`` joins the cluster named by ``$RAY_ADDRESS`` when it is
  set and otherwise starts a local Ray with ``workers`` CPUs, so a user who outgrows one
  machine adds machines instead of waiting. Ray is an optional dependency (``pip install
  mreg[cluster]``).
"""

from __future__ import annotations

import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor, as_completed

EXECUTORS = ("local", "ray")

# worker processes are spawned, not forked: the parent may already run JAX threads
_SPAWN = multiprocessing.get_context("spawn")


class ExecutorError(ValueError):
    """An unknown executor, or Ray asked for but not installed."""


def check_executor(executor):
    if executor not in EXECUTORS:
        raise ExecutorError(f"executor must be one of {EXECUTORS}, got {executor!r}")
    return executor


def run_sessions(simulate, store, jobs, *, executor="local", workers=1):
    """Run ``simulate(*job)`` for each job; ``store(result)`` here, per result as it completes."""
    check_executor(executor)
    jobs = [tuple(j) for j in jobs]
    if not jobs:
        return
    if executor == "ray":
        _run_ray(simulate, store, jobs, workers)
        return
    workers = max(1, min(int(workers), os.cpu_count() or 1, len(jobs)))
    if workers == 1:
        for job in jobs:
            store(simulate(*job))
        return
    with ProcessPoolExecutor(workers, mp_context=_SPAWN) as pool:
        futures = [pool.submit(simulate, *job) for job in jobs]
        for fut in as_completed(futures):
            store(fut.result())


def _run_ray(simulate, store, jobs, workers):
    try:
        import ray
    except ImportError as e:
        raise ExecutorError("executor='ray' needs Ray: pip install 'mreg[cluster]' (or ray)") from e
    started_here = not ray.is_initialized()
    if started_here:
        address = os.environ.get("RAY_ADDRESS") or None
        kwargs = {} if address else {"num_cpus": max(1, int(workers))}
        ray.init(address=address, include_dashboard=False, log_to_driver=False, **kwargs)
    try:
        task = ray.remote(num_cpus=1)(simulate)
        pending = [task.remote(*job) for job in jobs]
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            store(ray.get(ready[0]))
    finally:
        if started_here:
            ray.shutdown()
