# @package _global_
defaults:
  - default
trainer:
  max_epochs: 1
  limit_train_batches: 20
  profiler: simple
