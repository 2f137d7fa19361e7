_target_: lightning.pytorch.Trainer
default_root_dir: ${paths.output_dir}
accelerator: cpu
devices: 1
min_epochs: 1
max_epochs: 10
precision: 32-true
gradient_clip_val: 1.0
gradient_clip_algorithm: norm
log_every_n_steps: 5
check_val_every_n_epoch: 1
num_sanity_val_steps: 0
# Repeatable runs need it: resume-equals-uninterrupted depends on deterministic kernels.
deterministic: false
benchmark: false
