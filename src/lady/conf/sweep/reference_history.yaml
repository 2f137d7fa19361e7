# @package _global_
# The history table of docs/results.md: the reference recipe at T = 1 and T = 4, two seeds each.
#   python -m lady.train --multirun sweep=reference_history
#   python -m lady.report outputs/sweep_reference_history/multiruns/<stamp> --evaluate --simulate
defaults:
  - override /experiment: synth_reference
task_name: sweep_reference_history
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      data.history_frames: 1,4
      seed: 0,1
