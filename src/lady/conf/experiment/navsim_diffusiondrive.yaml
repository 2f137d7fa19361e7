# @package _global_
# LADY with DiffusionDrive's NAVSIM recipe: 10 history frames, 100 diffused anchors, ResNet-34 branches,
# batch 64 per GPU x 8 GPUs, AdamW 6e-4 with 3 warm-up epochs and a cosine decay (model=paper), 100 epochs.
# The LADY paper's own recipe is experiment=navsim_paper.
#   python -m lady.train experiment=navsim_diffusiondrive data.cache_dir=/data/navsim_cache
defaults:
  - override /data: navsim
  - override /model: paper
  - override /backbone: rwkv7
  - override /cross: lica
  - override /trainer: ddp
tags: [navsim, diffusiondrive]
data:
  history_frames: 10
  batch_size: 64
  num_workers: 8
anchors:
  k: 100
trainer:
  devices: 8
  max_epochs: 100
  log_every_n_steps: 50
callbacks:
  step_checkpoint:
    every_n_train_steps: 1000
