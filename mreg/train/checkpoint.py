"""orbax checkpoints of a TrainState, with the model signature and config saved alongside.

Layout of a checkpoint folder ``DIR`` (``OUT/checkpoints`` for a training run):

- ``DIR/signature.json``  ``mreg.models.model_signature`` of the model (architecture + widths)
- ``DIR/config.json``     the full training config (read back by ``read_config``)
- ``DIR/latest/<step>/``  the most recent states (orbax CheckpointManager, saved every
                          ``train.ckpt_every_steps`` and after each epoch), for resuming
- ``DIR/best/<step>/``    the state with the best validation metric (kept: 1)

Each orbax step holds two items: ``state`` (the TrainState pytree) and ``meta`` (JSON: the loop's
bookkeeping — epochs validated, history, best value, epochs without improvement).
Restoring checks ``signature.json`` against the expected model first, so a checkpoint of another
architecture or width fails with ``ModelMismatchError`` naming the differing fields instead of
an orbax shape error.

A checkpoint is named by its folder or by its name under the models folder (``models_dir()``:
``$MREG_MODELS_DIR``, else the checkpoints shipped in the package, ``mreg/shipped_models``:
``segmenter``, ``localiser``, ``tidy/segmenter``, ``tidy/localiser``).
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import jax
import orbax.checkpoint as ocp

from mreg import models
from mreg.config import to_dict


SHIPPED_MODELS_DIR = Path(__file__).resolve().parents[1] / "shipped_models"


class CheckpointError(ValueError):
    """A checkpoint folder that is missing or incomplete."""


def models_dir():
    """The folder of named checkpoints: $MREG_MODELS_DIR, else the shipped ones (``SHIPPED_MODELS_DIR``)."""
    return Path(os.environ.get("MREG_MODELS_DIR") or SHIPPED_MODELS_DIR)


def resolve_checkpoint(path_or_name):
    """A checkpoint folder: an existing path, else a name under ``models_dir()``."""
    p = Path(path_or_name)
    if (p / "signature.json").is_file():
        return p
    q = models_dir() / str(path_or_name)
    if (q / "signature.json").is_file():
        return q
    raise CheckpointError(f"no trained network at {p} (nor {q}): a checkpoint folder holds signature.json, "
                          f"config.json and best/<step>/ (made by mreg train)")


def _manager(path, keep):
    opts = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True, enable_async_checkpointing=False)
    return ocp.CheckpointManager(Path(path).resolve(), options=opts)


def model_cfg_signature(model_cfg):
    return models.model_signature(model_cfg.to_dict() if hasattr(model_cfg, "to_dict") else dict(model_cfg))


class Checkpointer:
    """Latest (for resume) and best (by validation metric) states of one training run."""

    def __init__(self, directory, cfg=None, keep_latest=2):
        self.dir = Path(directory).resolve()
        self.dir.mkdir(parents=True, exist_ok=True)
        if cfg is not None:
            sig = model_cfg_signature(cfg.model)
            sig_path = self.dir / "signature.json"
            if sig_path.is_file():  # resuming into a folder of another model: refuse
                models.check_signature(sig, json.loads(sig_path.read_text()), what=f"checkpoint {self.dir}")
            sig_path.write_text(json.dumps(sig, indent=2, sort_keys=True))
            (self.dir / "config.json").write_text(json.dumps(to_dict(cfg), indent=2, sort_keys=True))
        self.latest = _manager(self.dir / "latest", keep_latest)
        self.best = _manager(self.dir / "best", 1)

    def _save(self, mgr, step, state, meta):
        step = int(step)
        if step in mgr.all_steps():
            mgr.delete(step)
        mgr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                               meta=ocp.args.JsonSave(meta)))
        mgr.wait_until_finished()

    def save_latest(self, state, meta):
        self._save(self.latest, int(state.step), state, meta)

    def save_best(self, state, meta):
        self._save(self.best, int(state.step), state, meta)

    def latest_step(self):
        return self.latest.latest_step()

    def restore(self, template, which="latest", step=None):
        """(state, meta) restored into the structure of ``template`` (a state or its eval_shape)."""
        return restore(self.dir, template, which, step, managers=self)

    def close(self):
        self.latest.close()
        self.best.close()


def read_signature(directory):
    path = Path(directory) / "signature.json"
    if not path.is_file():
        raise CheckpointError(f"{directory} is not a checkpoint folder (no signature.json)")
    return json.loads(path.read_text())


def read_config(directory):
    """The training config saved with a checkpoint, as a locked ConfigDict, complete.

    A checkpoint keeps the config it was trained with; a key added to the training configs
    after it was written is missing there. This is the one place such keys are filled: from the
    task's current default config (``mreg/configs/train_<task>.py``), by
    ``fill_missing``; every saved key keeps its saved value. The code then reads every key as an
    attribute. A filled value is the current default: a key that shapes the saved state
    (``train.ema_decay`` > 0 adds the weight average) must keep a default that matches the
    checkpoints without it (the segmenter's 0.0).
    """
    import ml_collections

    from mreg.config import load_config
    from mreg.configs import CONFIGS_DIR

    path = Path(directory) / "config.json"
    if not path.is_file():
        raise CheckpointError(f"{directory} has no config.json")
    cfg = ml_collections.ConfigDict(json.loads(path.read_text()))
    if cfg.get("task") not in ("segmenter", "localiser"):
        raise CheckpointError(f"{path}: 'task' must be 'segmenter' or 'localiser', got {cfg.get('task')!r}")
    fill_missing(cfg, load_config(CONFIGS_DIR / f"train_{cfg.task}.py"))
    cfg.lock()
    return cfg


def fill_missing(cfg, default):
    """Add to ``cfg`` (in place) every key of ``default`` it lacks, at any depth; returns ``cfg``."""
    for key, value in default.items():
        if key not in cfg:
            cfg[key] = value
        elif hasattr(value, "items") and hasattr(cfg[key], "items"):
            fill_missing(cfg[key], value)
    return cfg


def restore(directory, template, which="best", step=None, expected_signature=None, managers=None):
    """Restore (state, meta) from ``directory/which`` ('best' or 'latest'; newest step unless given).

    ``template`` is a TrainState (or ``jax.eval_shape`` of one) of the expected model; with
    ``expected_signature`` (a model_signature dict) the stored signature is checked first.
    """
    directory = Path(directory).resolve()
    if which not in ("best", "latest"):
        raise CheckpointError(f"which must be 'best' or 'latest', got {which!r}")
    if expected_signature is not None:
        models.check_signature(expected_signature, read_signature(directory), what=f"checkpoint {directory}")
    own = managers is None
    mgr = _manager(directory / which, 1 if which == "best" else 2) if own else getattr(managers, which)
    try:
        step = mgr.latest_step() if step is None else int(step)
        if step is None:
            raise CheckpointError(f"no {which} checkpoint in {directory}")
        abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, template)
        load = lambda item: mgr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(item),
                                                                      meta=ocp.args.JsonRestore()))
        try:
            out = load(abstract)
        except ValueError:
            # a checkpoint whose state has no 'ema' item on disk (models/segmenter): a state
            # without weight averaging (ema None) restores from it field by field
            if not (dataclasses.is_dataclass(abstract) and getattr(abstract, "ema", 0) is None):
                raise
            out = load({f.name: getattr(abstract, f.name) for f in dataclasses.fields(abstract) if f.name != "ema"})
            out = {"state": template.replace(**out["state"]), "meta": out["meta"]}
        return out["state"], out["meta"]
    finally:
        if own:
            mgr.close()
