# @package _global_
# The mistake-log table of docs/results.md: the reference recipe without recovery samples, without and
# with mistake logs (30 % of the logs; lady.synth.generate.simulate_mistakes), two seeds, scored in
# closed loop.
#   python -m lady.train --multirun sweep=reference_mistakes
#   python -m lady.report outputs/sweep_reference_mistakes/multiruns/<stamp> --evaluate --simulate
defaults:
  - override /experiment: synth_reference
task_name: sweep_reference_mistakes
data:
  prepare_cache:
    recovery: 0.0
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      data.prepare_cache.mistakes: 0.0,0.3
      seed: 0,1
