# @package _global_
# The recovery-sample table of docs/results.md: the reference recipe without and with recovery samples
# (30 % of the logs; lady.synth.generate.simulate), scored in closed loop.
#   python -m lady.train --multirun sweep=reference_recovery
#   python -m lady.report outputs/sweep_reference_recovery/multiruns/<stamp> --evaluate --simulate
defaults:
  - override /experiment: synth_reference
task_name: sweep_reference_recovery
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      data.prepare_cache.recovery: 0.0,0.3
