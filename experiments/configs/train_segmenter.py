"""`mreg train segmenter`: the point-map U-Net, CPU-sized default.

Sized for <= 60 min on the 2-core CPU: base width 12, depth 3 (12-24-48-96), batch 16 of 128x128
crops (random crops of the stored 160x160 windows, flips, +-90
deg rotations, scale 0.9-1.1, online in the step), BCE + soft Dice, 30 epochs, early stopping on
validation weighted IoU (patience 6). The shipped model (models/segmenter) is this config on the
2,100-capture dataset (47 min here; width 8, the default before, 26 min and 1.5-1.9 points of
weighted IoU less). The paper size is
``--config.model.base_width=64 --config.model.depth=4`` (a GPU job). Loss: the paper's eq. 2
MSE with ReLU-head pre-training (``loss.kind='paper_mse'``, ``relu_pretrain_epochs``) or
``'bce_dice'`` (the default; it beat the paper's loss at 10 epochs: README). Step times measured
on this 2-core machine under a load average of ~11 (other jobs running): width 8 1.24 s/step
(12.9 crops/s), width 16 4.0 s/step (3.9 crops/s); 2-4x faster on an idle machine.
"""

import ml_collections


def get_config():
    c = ml_collections.ConfigDict()
    c.task = "segmenter"
    c.seed = 0
    c.model = dict(architecture="unet", base_width=12, depth=3, in_channels=4, use_batchnorm=True,
                   dropout=0.1)
    c.loss = dict(kind="bce_dice", relu_pretrain_epochs=2, bce_weight=1.0, dice_weight=1.0)
    c.optim = dict(lr=2e-3, weight_decay=1e-4, schedule="cosine", warmup_steps=100, end_factor=0.05,
                   clip_norm=1.0, b1=0.9, b2=0.999)
    c.train = dict(batch_size=16, eval_batch_size=32, epochs=30, patience=6, data_seed=0,
                   ckpt_every_steps=200, log_every_steps=20, monitor="weighted_iou", monitor_mode="max",
                   data_parallel=False, resume=True, progress=True)
    c.data = dict(source="dataset", dir="runs/dataset", split_mode="random", seed=0,
                  stored_size=160, n_synthetic=256, downscale=1.0,
                  labels="auto")  # or "ground_truth": train and test on the simulator's labels (an oracle)
    c.augment = dict(crop_size=128, hflip_prob=0.5, vflip_prob=0.5, rot_ks=(0, 1, 3),
                     scale_min=0.9, scale_max=1.1)
    c.eval = dict(checkpoint="models/segmenter", which="best", source="simulate", data_dir="", sim_sessions=4,
                  sim_poses=10, n_images=64, seed=12345,
                  tta="none")  # mreg evaluate: "h" / "hv" average the mirror images' probabilities (2 / 4 passes)
    return c
