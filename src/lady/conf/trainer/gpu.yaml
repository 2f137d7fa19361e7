defaults:
  - cpu
  - _self_
accelerator: gpu
devices: 1
# Mixed precision on GPU. bf16 rather than fp16 (DiffusionDrive used 16-mixed): the linear-attention
# decays and FLA kernels want bf16's range, and bf16 needs no loss scaling.
precision: bf16-mixed
log_every_n_steps: 50
