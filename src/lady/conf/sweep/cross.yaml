# @package _global_
# Paper ablation: linear cross-attention (LICA) against softmax cross-attention.
#   python -m lady.train --multirun sweep=cross
task_name: sweep_cross
baseline: false
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      cross: lica,softmax
