# Halve the learning rate when the monitored validation metric has not improved for `patience` epochs
# (the LADY paper's schedule). Set model.scheduler_monitor (val/pdms) and model.scheduler_interval=epoch.
_target_: torch.optim.lr_scheduler.ReduceLROnPlateau
_partial_: true
mode: max
factor: 0.5
patience: 10
