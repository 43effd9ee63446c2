"""`mreg train segmenter`: the point-map U-Net with the colour crop, CPU-sized default.

Sized for <= 60 min on the 2-core CPU: base width 12, depth 3 (12-24-48-96), 7 input channels
(the point map, its validity and the registered colour crop: ``model.in_channels=7``; the paper's
depth-only network is ``in_channels=4``), batch 16 of 128x128 crops (random crops of the stored
160x160 windows, flips, +-90 deg rotations, scale 0.9-1.1, photometric jitter of the colour,
online in the step), BCE + soft Dice, 30 epochs, early stopping on validation weighted IoU
(patience 6). The shipped model (mreg/shipped_models/segmenter) is this config on the 2,100-capture dataset
``runs/dataset_v3b`` (49 min here; README for its figures and the depth-only one's). The paper
size is ``--config.model.base_width=64 --config.model.depth=4`` (a GPU job). Loss: the paper's
eq. 2 MSE with ReLU-head pre-training (``loss.kind='paper_mse'``, ``relu_pretrain_epochs``) or
``'bce_dice'`` (the default; it beat the paper's loss at 10 epochs: README). Step time on this
2-core machine: width 12 about 1.0 s per step of 16 crops on an idle machine (78 steps per
epoch); width 16 took about three times width 8's step time.
"""

import ml_collections


def get_config():
    c = ml_collections.ConfigDict()
    c.task = "segmenter"
    c.seed = 0
    c.model = dict(architecture="unet", base_width=12, depth=3, in_channels=7, use_batchnorm=True,
                   dropout=0.1)
    c.loss = dict(kind="bce_dice", relu_pretrain_epochs=2, bce_weight=1.0, dice_weight=1.0)
    c.optim = dict(lr=2e-3, weight_decay=1e-4, schedule="cosine", warmup_steps=100, end_factor=0.05,
                   clip_norm=1.0, b1=0.9, b2=0.999)
    c.train = dict(batch_size=16, eval_batch_size=32, epochs=30, patience=6, data_seed=0,
                   ckpt_every_steps=200, log_every_steps=20, monitor="weighted_iou", monitor_mode="max",
                   data_parallel=False, resume=True, progress=True,
                   init_from="")  # a trained checkpoint (folder or name, e.g. segmenter): fine-tune from its weights
    c.data = dict(source="dataset", dir="runs/dataset", split_mode="random", seed=0,
                  stored_size=160, n_synthetic=256, downscale=1.0,
                  labels="auto")  # or "ground_truth": train and test on the simulator's labels (an oracle)
    c.augment = dict(crop_size=128, hflip_prob=0.5, vflip_prob=0.5, rot_ks=(0, 1, 3),
                     scale_min=0.9, scale_max=1.1,
                     photometric=True, brightness=0.15, contrast=0.2, saturation=0.3)  # colour crop only
    # eval.checkpoint: a checkpoint folder, or a name under $MREG_MODELS_DIR, else mreg/shipped_models
    c.eval = dict(checkpoint="segmenter", which="best", source="simulate", data_dir="", sim_sessions=4,
                  sim_poses=10, n_images=64, seed=12345,
                  tta="none")  # mreg evaluate: "h" / "hv" average the mirror images' probabilities (2 / 4 passes)
    return c
