defaults:
  - model_checkpoint
  - step_checkpoint
  - rng_state
  - lr_monitor
  - bev_images
  - progress_bar
  - model_summary
  - _self_
