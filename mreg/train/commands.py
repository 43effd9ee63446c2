"""``mreg train localiser|segmenter``, ``mreg sweep`` and ``mreg evaluate segmenter|localiser``.

Command functions ``(cfg, out_dir, args) -> results dict`` for ``mreg.cli.COMMANDS``. The network
positional (``add_network_arg``) also switches the default ``--config`` from
``train_segmenter.py`` to ``train_localiser.py`` when ``--config`` is not given.

Data (``cfg.data.source``):

- ``'synthetic'``: ``mreg.train.synthetic`` arrays (``data.n_synthetic`` samples, seeded by
  ``data.seed``), for smoke runs and timing;
- ``'dataset'``: a ``mreg make-dataset`` folder ``data.dir`` read with ``mreg.data.dataset``,
  split by ``split_captures`` (``data.split_fractions``; ``data.split_mode`` 'random' = the
  paper's, 'session' = leakage-free). Augmentation is applied online inside the train step, so
  the captures are used directly. ``data.labels`` 'auto' (the default: the automatic labels, the paper's protocol) or
  'ground_truth' (every split labelled by the simulator, ``gt_arrays``: an oracle run that
  measures what the automatic labels' errors cost the network). Localiser images are
  centre-cropped to ``data.crop_hw`` (the paper's 355x627) and downscaled by ``data.downscale``
  (area mean) to ``data.input_hw``.

``EVAL_DATA_HOOK`` (``evaluation_data``) makes the test arrays for ``mreg evaluate``; the
simulation of a fresh test set plugs in there (``eval.data_dir`` or synthetic until then).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from mreg.config import ConfigError, UserError

# jax-heavy modules are imported inside the functions, so the CLI can import add_network_arg
# when it builds its parser without loading jax.

NETWORKS = ("segmenter", "localiser")


class _NetworkAction(argparse.Action):
    """Store the network and, if --config is still the segmenter default, use train_<network>.py."""

    def __init__(self, *a, default_config=None, **kw):
        super().__init__(*a, **kw)
        self.default_config = default_config

    def __call__(self, parser, namespace, value, option_string=None):
        setattr(namespace, self.dest, value)
        if self.default_config and getattr(namespace, "config", None) == self.default_config:
            namespace.config = str(Path(self.default_config).with_name(f"train_{value}.py"))


def add_network_arg(sp):
    """The positional ``localiser|segmenter`` (for ``train`` and ``evaluate``)."""
    sp.add_argument("network", choices=NETWORKS, action=_NetworkAction,
                    default_config=sp.get_default("config"), help="which network")


def _check_network(cfg, args):
    net = getattr(args, "network", None)
    if net is not None and cfg.task != net:
        raise ConfigError(f"config is for task {cfg.task!r} but the command asks for {net!r} "
                          f"(use --config mreg/configs/train_{net}.py)")


# ----------------------------------------------------------------------------- data

def downscale_area(img, f):
    """(N, H, W, C) -> (N, H//f, W//f, C) by averaging f x f blocks (uint8 in, uint8 out)."""
    f = int(f)
    if f == 1:
        return img
    N, H, W, C = img.shape
    h, w = H // f, W // f
    x = img[:, :h * f, :w * f].reshape(N, h, f, w, f, C).astype(np.float32).mean((2, 4))
    return np.clip(np.round(x), 0, 255).astype(np.uint8)


def prepare_localiser_arrays(rgb, centre_rc, crop_hw=(355, 627), downscale=2):
    """Centre-crop full images to ``crop_hw`` and downscale: (rgb uint8, centre_rc float32 (N, 2)).

    Block j of the downscaled image averages source pixels f*j .. f*j+f-1, so a source
    coordinate u maps to (u - (f-1)/2) / f; errors in the output's pixels times f are errors in
    source pixels (``data.downscale`` in the results).
    """
    from mreg.train import steps

    rgb = np.asarray(rgb)
    N, H, W, _ = rgb.shape
    ch, cw = crop_hw
    if H < ch or W < cw:
        raise steps.DataMismatchError(f"localiser images {H}x{W} are smaller than the crop {ch}x{cw}")
    r0, c0 = (H - ch) // 2, (W - cw) // 2
    crop = rgb[:, r0:r0 + ch, c0:c0 + cw]
    c = np.asarray(centre_rc, np.float64) - [r0, c0]
    f = int(downscale)
    return {"rgb": downscale_area(crop, f), "centre_rc": ((c - (f - 1) / 2) / f).astype(np.float32)}


def _synthetic(cfg, n, seed):
    from mreg.train import synthetic

    if cfg.task == "segmenter":
        arrays = synthetic.segmenter_arrays(n, int(cfg.data.stored_size), seed)
        if not _uses_rgb(cfg):
            arrays.pop("rgb")
        return arrays
    return synthetic.localiser_arrays(n, tuple(cfg.data.input_hw), seed)


def _uses_rgb(cfg):
    return cfg.task == "segmenter" and int(cfg.model.in_channels) == 7


def _with_rgb(cfg, ds, idx, arrays):
    """Add the colour crops registered to the point-map crops for a 7-channel segmenter."""
    if _uses_rgb(cfg):
        from mreg.data import dataset

        arrays["rgb"] = dataset.rgb_crops(ds["rgb"][idx], ds["crop_origin"][idx], ds["xyz"].shape[1])
    return arrays


def _task_arrays(cfg, ds, idx):
    if cfg.task == "segmenter":
        return _with_rgb(cfg, ds, idx, {k: ds[k][idx] for k in ("xyz", "valid", "label")})
    return prepare_localiser_arrays(ds["rgb"][idx], ds["centre_rc"][idx], tuple(cfg.data.crop_hw),
                                    int(cfg.data.downscale))


def training_data(cfg):
    """{'train', 'val', 'test'} arrays for ``cfg.task`` from ``cfg.data`` (see module doc)."""
    from mreg.train import synthetic

    src = cfg.data.source
    if src == "synthetic":
        arrays = _synthetic(cfg, int(cfg.data.n_synthetic), int(cfg.data.seed))
        return synthetic.split(arrays, tuple(cfg.data.split_fractions))
    if src == "dataset":
        from mreg.data import dataset

        ds = dataset.load_dataset(cfg.data.dir)
        splits = dataset.split_captures(ds["session"], ds["camera_pose_id"], tuple(cfg.data.split_fractions),
                                  mode=cfg.data.split_mode, seed=int(cfg.data.seed))
        labels = cfg.data.labels
        if labels not in ("auto", "ground_truth"):
            raise ConfigError(f"data.labels must be 'auto' or 'ground_truth', got {labels!r}")
        arrays = gt_arrays if labels == "ground_truth" else _task_arrays
        return {k: arrays(cfg, ds, np.sort(v)) for k, v in splits.items()}
    raise ConfigError(f"data.source must be 'synthetic' or 'dataset', got {src!r}")


def gt_arrays(cfg, ds, idx):
    """Like ``_task_arrays`` but with the simulator's ground truth: the femur class of
    ``gt_label`` on the valid-depth pixels for the segmenter (a pixel without depth has no point
    to segment; the automatic labels and the label IoU count valid pixels only too), the centre of
    the true femur pixels with valid depth for the localiser."""
    if cfg.task == "segmenter":
        label = (ds["gt_label"][idx] == 1) & ds["valid"][idx]
        return _with_rgb(cfg, ds, idx, {"xyz": ds["xyz"][idx], "valid": ds["valid"][idx],
                                        "label": label.astype(np.uint8)})
    centre = []
    for i in idx:
        r, c = np.nonzero((ds["gt_label"][i] == 1) & ds["valid"][i])
        centre.append(np.array([r.mean(), c.mean()]) + ds["crop_origin"][i] if len(r) else ds["centre_rc"][i])
    return prepare_localiser_arrays(ds["rgb"][idx], np.asarray(centre, np.float32), tuple(cfg.data.crop_hw),
                                    int(cfg.data.downscale))


def simulate_test_set(cfg, out_dir):
    """Simulate a fresh, seeded test dataset (``eval.sim_sessions`` x ``eval.sim_poses`` captures,
    seed ``eval.seed``: never the training data's seed) into ``out_dir``; returns the dataset dict."""
    from mreg.config import load_config
    from mreg.configs import CONFIGS_DIR
    from mreg.data import dataset, make

    dcfg = load_config(CONFIGS_DIR / "dataset.py", [f"seed={int(cfg.eval.seed)}",
                                                   f"n_sessions={int(cfg.eval.sim_sessions)}",
                                                   f"poses_per_session={int(cfg.eval.sim_poses)}"])
    make.run(dcfg, out_dir)
    return dataset.load_dataset(out_dir)


def evaluation_data(cfg, trained_cfg, out_dir=None):
    """Test arrays for ``mreg evaluate`` against the simulator's ground truth: the dataset folder
    ``eval.data_dir`` if given, else a freshly simulated test set (``simulate_test_set``);
    ``eval.source='synthetic'`` uses synthetic arrays (smoke tests)."""
    if cfg.eval.source == "synthetic":
        return _synthetic(trained_cfg, int(cfg.eval.n_images), int(cfg.eval.seed))
    d = cfg.eval.data_dir
    if d:
        from mreg.data import dataset

        ds = dataset.load_dataset(d)
    else:
        ds = simulate_test_set(cfg, Path(out_dir or "runs/evaluate") / "test_set")
    return gt_arrays(trained_cfg, ds, np.arange(len(ds["session"])))


EVAL_DATA_HOOK = evaluation_data
TRAIN_DATA_HOOK = training_data


# ----------------------------------------------------------------------------- commands

def train_cmd(cfg, out_dir, args):
    """``mreg train localiser|segmenter``: train, keep the best checkpoint, test metrics."""
    from mreg.train import loop

    _check_network(cfg, args)
    data = TRAIN_DATA_HOOK(cfg)
    return loop.train(cfg, data, out_dir, resume=bool(cfg.train.resume), progress=bool(cfg.train.progress))


def sweep_cmd(cfg, out_dir, args):
    """``mreg sweep``: vmapped hyperparameter sweep; table, plot and per-member results."""
    from mreg.train import sweep

    return sweep.sweep(cfg, TRAIN_DATA_HOOK(cfg), out_dir, progress=bool(cfg.train.progress))


def evaluate_cmd(cfg, out_dir, args):
    """``mreg evaluate segmenter|localiser``: metrics of ``eval.checkpoint`` on fresh test data."""
    from mreg.train import loop, steps
    from mreg.train.checkpoint import CheckpointError, resolve_checkpoint

    _check_network(cfg, args)
    try:
        ckpt = resolve_checkpoint(cfg.eval.checkpoint)
    except CheckpointError as e:
        raise UserError(str(e)) from e
    task, state, saved = loop.load_trained(ckpt, cfg.eval.which)
    if saved.task != cfg.task:
        raise ConfigError(f"checkpoint {ckpt} holds a {saved.task}, not a {cfg.task}")
    arrays = EVAL_DATA_HOOK(cfg, saved, out_dir)
    steps.check_arrays(task, arrays, "evaluation data")
    bs = int(saved.train.eval_batch_size)
    tta = str(cfg.eval.tta)
    from mreg.models.localiser import TTA_FLIPS

    if tta not in TTA_FLIPS:
        raise ConfigError(f"eval.tta must be one of {sorted(TTA_FLIPS)}, got {tta!r}")
    per = loop.evaluate_arrays(task, steps.make_eval_step(task, tta), state, arrays, bs)
    res = loop.summarize_task(task, per, float(saved.data.downscale))
    res.update({"checkpoint": str(ckpt), "step": int(state.step), "task": task.kind})
    res["tta"] = tta
    return res
