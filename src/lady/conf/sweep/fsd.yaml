# @package _global_
# Paper ablation: feature state dropout (fused tokens p=0.1, ego status p=0.5) on and off.
#   python -m lady.train --multirun sweep=fsd
task_name: sweep_fsd
baseline: false
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      fsd: enabled,disabled
