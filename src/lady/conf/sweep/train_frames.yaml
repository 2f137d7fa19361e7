# @package _global_
# Paper ablation: training history length (1, 4, 10 frames), one run per value.
#   python -m lady.train --multirun sweep=train_frames
#   python -m lady.report outputs/sweep_train_frames/multiruns/<stamp>
# Demo-sized (the default experiment); add experiment=navsim_paper data.cache_dir=... for the paper.
task_name: sweep_train_frames
baseline: false
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      data.history_frames: 1,4,10
