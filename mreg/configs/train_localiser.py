"""`mreg train localiser`: the AlexNet-like ROI localiser on half-resolution RGB.

The paper's input is the RGB image cropped to 355x627; on this CPU the crop is downscaled by 2
(area mean) to 177x313, and the DEFAULT widths (24-64-96-96-64) are used; reported errors
``loc_error_px_*`` are in full-resolution pixels (x ``data.downscale``), as the paper's 5.2 px.
The paper size is ``--config.model.widths='(96, 256, 384, 384, 256)' --config.data.downscale=1
--config.data.input_hw='(355, 627)'``. Loss: the distance to the target plus the heatmap's JS
divergence from a Gaussian at it (``distance_js``, DSNT's); the paper's squared distance is
``--config.loss.kind=sq_distance``. Augmentation, in this order: flips, photometric jitter and a
random similarity warp of the input (shift +-12 input px, scale 0.9-1.1, roll +-10 deg; the target
moves with it). Validation,
the best checkpoint and ``mreg evaluate`` use a moving average of the weights (``train.ema_decay``).
Measured: ~330 ms a train step (batch 16 at 177x313, default widths), 28 s an epoch of 1,260
images with its validation (2,772 s / 100) on this 2-core machine.
The shipped model (mreg/shipped_models/localiser) is this config on ``runs/dataset_v3b`` (2,100 captures):
100 epochs, 46 min here (best epoch 100); test split 2.92 px, 2.58 px with the four-pass flips
(``mreg evaluate --config.eval.tta=hv``); 3.02 px on 50 fresh captures. The raw weights of the same
step score 2.95 px on the test split. The 90-epoch run before it (no averaging, the jitter after
the warp) scored 3.06 / 2.68 px. After 8 epochs each on the same data (no warp): squared distance
5.13 px, distance 4.81, distance + JS 4.82.
"""

import ml_collections


def get_config():
    c = ml_collections.ConfigDict()
    c.task = "localiser"
    c.seed = 0
    c.model = dict(architecture="localiser", widths=(24, 64, 96, 96, 64), dropout=0.1, pool_after=(0, 1))
    # "sq_distance" (the paper's), "distance", or "distance_js" (+ js_weight x the heatmap's JS
    # divergence from a Gaussian of js_sigma_px input px at the target)
    c.loss = dict(kind="distance_js", js_weight=1.0, js_sigma_px=16.0)
    c.optim = dict(lr=1e-3, weight_decay=1e-4, schedule="cosine", warmup_steps=100, end_factor=0.05,
                   clip_norm=10.0, b1=0.9, b2=0.999)
    # ema_decay: validation, the checkpoints' users and `mreg evaluate` run a moving average of the
    # weights (horizon ~1 / (1 - decay) = 500 steps, 6 epochs)
    c.train = dict(batch_size=16, eval_batch_size=32, epochs=100, patience=15, data_seed=0,
                   ckpt_every_steps=200, log_every_steps=20, monitor="loc_error_px", monitor_mode="min",
                   data_parallel=False, resume=True, progress=True, ema_decay=0.998,
                   init_from="")  # a trained checkpoint (folder or name, e.g. localiser): fine-tune from its weights
    c.data = dict(source="dataset", dir="runs/dataset", split_mode="random", seed=0,
                  crop_hw=(355, 627), downscale=2, input_hw=(177, 313), n_synthetic=256,
                  labels="auto")  # or "ground_truth": the centre of the true femur pixels (an oracle)
    # flips, a random similarity warp (shift +-shift_px input px per axis, scale, roll +-rot_deg; the
    # target moves with it) and photometric jitter
    c.augment = dict(hflip_prob=0.5, vflip_prob=0.5, brightness=0.15, contrast=0.2, saturation=0.3,
                     shift_px=12.0, scale_min=0.9, scale_max=1.1, rot_deg=10.0)
    # eval.checkpoint: a checkpoint folder, or a name under $MREG_MODELS_DIR, else mreg/shipped_models
    c.eval = dict(checkpoint="localiser", which="best", source="simulate", data_dir="", sim_sessions=4,
                  sim_poses=10, n_images=64, seed=12345,
                  tta="none")  # mreg evaluate: "h" / "hv" average the mirror images' predictions (2 / 4 passes)
    return c
