# @package _global_
# The default run: LADY `tiny` on the synthetic world, CPU. Sized to finish in a few minutes on
# 2 cores and to beat the constant-velocity baseline's PDMS on the held-out logs.
defaults:
  - override /data: synthetic
  - override /model: tiny
  - override /trainer: cpu
tags: [demo]
