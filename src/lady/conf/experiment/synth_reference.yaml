# @package _global_
# The reference recipe on the synthetic world: the run whose checkpoints the history, extrapolation,
# Best-of-N and closed-loop tables of docs/results.md are made from.
#   python -m lady.train experiment=synth_reference                   # one run, T = 4
#   python -m lady.train --multirun sweep=reference_history           # T = 1 and 4, seeds 0 and 1
# Sized from a measurement (docs/training.md, "Reference recipe"): on the shared 2-core CPU a T = 4 step
# (batch 16, `tiny`) took 10 s with 8 busy processes (1 s when the machine is free), so an hour buys
# ~300-3600 steps depending on the load. The time goes to data rather than epochs (logs are free;
# the demo passes over its 56 train logs three times): 100 logs x 30 frames, a 70 / 10 / 20 split
# (20 unseen test logs; the split is random by log, so with seed 0 a family has 1-5 of them), 2 epochs
# (262 steps at batch 16), the demo's learning rate and warm-up. The agent prediction head is on (its
# loss weight in model.net.loss_weights), feature state dropout off as in the demo. The cache stays gzip:
# at this size its packed form is not faster end to end (docs/data.md, "Packed figures").
defaults:
  - override /data: synthetic
  - override /model: tiny
  - override /trainer: cpu
  - override /fsd: disabled
tags: [synth_reference]
data:
  split: [0.7, 0.1, 0.2]
  prepare_cache:
    logs: 100
    frames_per_log: 30
trainer:
  max_epochs: 2
model:
  optimizer:
    lr: 2e-3
