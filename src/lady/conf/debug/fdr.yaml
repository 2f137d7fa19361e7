# @package _global_
# One training, validation and test batch (`debug=fdr`).
defaults:
  - default
trainer:
  fast_dev_run: true
