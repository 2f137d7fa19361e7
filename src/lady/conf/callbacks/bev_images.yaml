# TensorBoard images: BEV view of fixed validation samples (ground truth, every candidate coloured
# by its predicted score, the selected plan), refreshed each validation epoch.
bev_images:
  _target_: lady.lit.callbacks.BEVImageLogger
  num_samples: 4
