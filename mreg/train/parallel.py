"""Data-parallel training with jax.sharding: one 'data' mesh axis, params replicated, batch sharded.

``make_sharded_steps(task, mesh)`` jits the ordinary ``train_step`` / ``eval_step`` with
``in_shardings=(replicated, batch sharded on 'data')`` and replicated outputs; XLA's SPMD
partitioner inserts the gradient all-reduce, and batch-norm statistics are computed over the
*global* batch, so a sharded step equals the single-device step on the same global batch (to
float tolerance: the reductions are summed in another order). Enable it in training with
``train.data_parallel = True``; ``train.batch_size`` (and ``eval_batch_size``) must be divisible
by the number of devices.

Multi-host: ``maybe_initialize_distributed()`` calls ``jax.distributed.initialize`` when these
environment variables are set (all three, on every process):

- ``JAX_COORDINATOR_ADDRESS``  host:port of process 0's coordinator, e.g. ``10.0.0.1:1234``
- ``JAX_NUM_PROCESSES``        number of processes (hosts)
- ``JAX_PROCESS_ID``           this process's index, 0 .. JAX_NUM_PROCESSES-1

Every process computes the same global batch order (it is a pure function of the seed and
epoch) and hands only its own contiguous slice of rows to the devices it owns
(``jax.make_array_from_process_local_data``), so no data moves between hosts.
"""

from __future__ import annotations

import os

import numpy as np
import jax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from mreg.train import steps

ENV_VARS = ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID")


class DistributedConfigError(ValueError):
    """Incomplete or invalid multi-host environment variables."""


def distributed_settings(env=None):
    """kwargs for ``jax.distributed.initialize`` from the environment, or None when not set."""
    env = os.environ if env is None else env
    present = [v for v in ENV_VARS if env.get(v)]
    if not present:
        return None
    if len(present) != len(ENV_VARS):
        missing = [v for v in ENV_VARS if v not in present]
        raise DistributedConfigError(f"multi-host needs {', '.join(ENV_VARS)}; missing {', '.join(missing)}")
    try:
        n, pid = int(env["JAX_NUM_PROCESSES"]), int(env["JAX_PROCESS_ID"])
    except ValueError as e:
        raise DistributedConfigError(f"JAX_NUM_PROCESSES / JAX_PROCESS_ID must be integers: {e}") from e
    if n < 1 or not 0 <= pid < n:
        raise DistributedConfigError(f"JAX_PROCESS_ID {pid} must be in [0, {n}) (JAX_NUM_PROCESSES {n})")
    return {"coordinator_address": env["JAX_COORDINATOR_ADDRESS"], "num_processes": n, "process_id": pid}


_INITIALIZED = False


def maybe_initialize_distributed(env=None):
    """Initialise multi-host JAX when the variables above are set; True if it did (once)."""
    global _INITIALIZED
    kw = distributed_settings(env)
    if kw is None or _INITIALIZED:
        return _INITIALIZED
    jax.distributed.initialize(**kw)
    _INITIALIZED = True
    return True


def make_mesh(devices=None):
    """1-D Mesh over ``devices`` (default: all, every process's) with axis name 'data'."""
    maybe_initialize_distributed()
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices), ("data",))


def replicated(mesh):
    return NamedSharding(mesh, P())


def batch_sharding(mesh):
    return NamedSharding(mesh, P("data"))


def _check_divisible(batch, mesh):
    n = mesh.devices.size
    for k, v in batch.items():
        if v.shape[0] % n:
            raise steps.DataMismatchError(f"batch {k!r} has {v.shape[0]} rows, not divisible by {n} devices "
                                       f"(make train.batch_size / eval_batch_size a multiple of {n})")


def shard_batch(batch, mesh):
    """Place a global batch (dict of NumPy arrays, rows on axis 0) sharded over 'data'."""
    _check_divisible(batch, mesh)
    sh = batch_sharding(mesh)
    if jax.process_count() == 1:
        return jax.device_put(batch, sh)
    pc, pi = jax.process_count(), jax.process_index()
    out = {}
    for k, v in batch.items():
        rows = v.shape[0] // pc
        out[k] = jax.make_array_from_process_local_data(sh, v[pi * rows:(pi + 1) * rows], v.shape)
    return out


def replicate(tree, mesh):
    """Place a pytree (a TrainState) replicated on every device of the mesh."""
    return jax.device_put(tree, replicated(mesh))


def make_sharded_steps(task, mesh):
    """(train_step, eval_step) jitted with params replicated and the batch sharded on 'data'."""
    rep, dat = replicated(mesh), batch_sharding(mesh)
    ts = jax.jit(lambda s, b: steps.train_step(task, s, b), in_shardings=(rep, dat),
                 out_shardings=(rep, rep), donate_argnums=(0,))
    es = jax.jit(lambda s, b: steps.eval_step(task, s, b)[0], in_shardings=(rep, dat), out_shardings=rep)
    return ts, es
