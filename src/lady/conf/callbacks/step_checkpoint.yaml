# Also refresh checkpoints/last.ckpt every N optimiser steps, so a run killed mid-epoch loses at
# most N steps: `python -m lady.train ckpt_path=<run>/checkpoints/last.ckpt`.
step_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  every_n_train_steps: 200
  save_top_k: 0
  save_last: true
  enable_version_counter: false
