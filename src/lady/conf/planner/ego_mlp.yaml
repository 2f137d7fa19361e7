# NAVSIM's ego-status MLP baseline: fitted on the train split of the evaluated data before scoring
# (status -> trajectory, L1, Adam); no history.
name: ego_mlp
baseline:
  _target_: lady.metrics.EgoStatusMLP
  hidden: 512
fit:
  epochs: 50
  lr: 1e-3
  batch_size: 256
  seed: 0
