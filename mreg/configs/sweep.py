"""`mreg sweep`: a vmapped sweep of the segmenter over learning rate, loss and seed.

All members train at once in one jitted vmapped step (mreg.train.sweep); the members are the
Cartesian product of the ``sweep`` lists (an empty list keeps the base value). Small by
default (width 4, 8 members, BCE+Dice weights) so it runs in minutes on the CPU.
"""

import importlib.util
from pathlib import Path


def get_config():
    spec = importlib.util.spec_from_file_location("train_segmenter_base", Path(__file__).with_name("train_segmenter.py"))
    base = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(base)
    c = base.get_config()
    c.model.base_width = 4
    c.loss.kind = "bce_dice"
    c.train.epochs = 4
    c.train.patience = 0
    c.optim.warmup_steps = 10
    c.data.source = "synthetic"
    c.data.n_synthetic = 160
    c.sweep = dict(lr=[1e-3, 3e-3], weight_decay=[], seed=[0, 1], bce_weight=[1.0, 0.3], dice_weight=[])
    return c
