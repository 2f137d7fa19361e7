# Events go straight into <run>/tensorboard/ (no version_N subfolders): one run, one logdir.
tensorboard:
  _target_: lightning.pytorch.loggers.TensorBoardLogger
  save_dir: ${paths.output_dir}/tensorboard
  name: ""
  version: ""
  log_graph: false
  # The hparams tab gets the final metrics from lady.train instead of a placeholder hp_metric.
  default_hp_metric: false
