# @package _global_
# The temporal-extrapolation table of docs/results.md (paper Table 5): LICA against softmax
# cross-attention, both trained on the reference recipe at T = 4, then evaluated at N = 1 ... 20, inf.
#   python -m lady.train --multirun sweep=reference_cross
#   python -m lady.report outputs/sweep_reference_cross/multiruns/<stamp> --evaluate
defaults:
  - override /experiment: synth_reference
task_name: sweep_reference_cross
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      cross: lica,softmax
