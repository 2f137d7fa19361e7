# Optional: default callbacks + an exponential moving average of the weights, used for validation,
# testing and the saved weights (`callbacks=ema`).
defaults:
  - default
  - _self_
ema:
  _target_: lightning.pytorch.callbacks.EMAWeightAveraging
  decay: 0.999
  update_starting_at_step: 100
