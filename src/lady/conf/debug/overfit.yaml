# @package _global_
# Overfit 3 batches: the loss must fall towards zero if the model and loss are wired right.
defaults:
  - default
trainer:
  max_epochs: 50
  overfit_batches: 3
