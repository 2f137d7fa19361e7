# The paper's model: ResNet-34 camera and LiDAR branches at NAVSIM resolution, 4-stage temporal
# fusion, LICA, truncated-diffusion decoder. Optimiser and schedule as DiffusionDrive
# (DiffusionDrive's recipe): AdamW 6e-4, wd 1e-4, 3 warm-up epochs, cosine to 1e-6, per epoch.
defaults:
  - tiny
  - override scheduler: diffusiondrive
  - _self_
net:
  size: paper
optimizer:
  lr: 6e-4
scheduler_interval: epoch
