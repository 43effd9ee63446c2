"""The training state: one pytree holding everything a train step reads and writes.

``TrainState`` fields (all arrays, so the state can be jitted, donated, vmapped over for a
sweep, sharded and checkpointed as one pytree):

- ``params``      flax parameters
- ``batch_stats`` flax batch-norm running statistics (an empty dict for models without BN)
- ``opt_state``   optax state; the learning rate and weight decay live in it
                  (``optax.inject_hyperparams``), so a sweep vmaps over them
- ``step``        int32 scalar, optimizer steps taken
- ``rng``         PRNG key (uint32 (2,)); step ``s`` uses ``fold_in(rng, s)`` for dropout and
                  augmentation, so randomness is a pure function of (seed, step)
- ``hparams``     dict of float32 scalars read by the loss (loss weights, the ReLU-pretraining
                  length in steps): traced values, so a sweep can vmap over them too
- ``ema``         None, or ``{'params', 'batch_stats'}``: an exponential moving average of both
                  (``train.ema_decay``), the weights that validation, the checkpoints' users and
                  ``mreg evaluate`` run (``averaged``); None adds no leaves, so a state
                  without averaging restores from a checkpoint that has no ``ema`` item
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct


class TrainState(struct.PyTreeNode):
    params: Any
    batch_stats: Any
    opt_state: Any
    step: jnp.ndarray
    rng: jnp.ndarray
    hparams: Any
    ema: Any = None

    def step_key(self):
        """PRNG key for this step: ``fold_in(rng, step)``."""
        return jax.random.fold_in(self.rng, self.step)


def averaged(state):
    """The state to evaluate: its moving-average weights in place of the raw ones when it has them."""
    if state.ema is None:
        return state
    return state.replace(params=state.ema["params"], batch_stats=state.ema["batch_stats"])


def learning_rate(state):
    """Current base learning rate held in the optimizer state (before any schedule factor)."""
    return find_hyperparams(state.opt_state)["learning_rate"]


def find_hyperparams(opt_state):
    """The ``hyperparams`` dict of the first ``inject_hyperparams`` state in ``opt_state``."""
    for node in jax.tree_util.tree_leaves(opt_state, is_leaf=lambda x: hasattr(x, "hyperparams")):
        if hasattr(node, "hyperparams"):
            return node.hyperparams
    raise KeyError("optimizer state holds no inject_hyperparams state")
