# @package _global_
# The paper's Bench2Drive setting: routes streamed in order, the state carried across chunks
# (truncated back-propagation), ResNet-34 branches, 10-frame chunks.
#   python -m lady.train experiment=b2d_paper data.cache_dir=/data/b2d_routes data.prepare_cache=null
defaults:
  - override /data: bench2drive
  - override /model: paper
  - override /backbone: rwkv7
  - override /cross: lica
  - override /trainer: ddp
tags: [bench2drive, paper]
data:
  expected_profile: navsim
  chunk_frames: 10
  batch_size: 8
  num_workers: 8
anchors:
  k: 20
trainer:
  devices: 8
  max_epochs: 60
callbacks:
  step_checkpoint:
    every_n_train_steps: 1000
