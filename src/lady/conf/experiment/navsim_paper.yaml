# @package _global_
# The paper's NAVSIM setting: 10 history frames, 100 diffused anchors, ResNet-34 branches,
# batch 64 per GPU x 8 GPUs, DiffusionDrive's optimiser and schedule, 100 epochs.
#   python -m lady.train experiment=navsim_paper data.cache_dir=/data/navsim_cache
defaults:
  - override /data: navsim
  - override /model: paper
  - override /backbone: rwkv7
  - override /cross: lica
  - override /trainer: ddp
tags: [navsim, paper]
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
