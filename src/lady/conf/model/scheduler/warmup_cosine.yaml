# Linear warm-up then cosine decay to min_lr (DiffusionDrive's schedule); `total` comes from the trainer.
_target_: lady.lit.schedules.WarmupCosineLR
_partial_: true
warmup: 20
min_lr: 1e-6
