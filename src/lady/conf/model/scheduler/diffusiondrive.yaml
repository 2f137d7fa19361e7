# DiffusionDrive's schedule, stepped per epoch: 3 warm-up epochs, then cosine to 1e-6.
defaults:
  - warmup_cosine
  - _self_
warmup: 3
min_lr: 1e-6
