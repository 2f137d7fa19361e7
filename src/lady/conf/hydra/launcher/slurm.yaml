# Optional extra (`pip install -e ".[slurm]"`): run each sweep job as a SLURM job through
# hydra-submitit-launcher, one task per GPU so Lightning's DDP picks up SLURM's ranks.
#   python -m lady.train --multirun sweep=backbones hydra/launcher=slurm trainer=ddp \
#     hydra.launcher.partition=gpu hydra.launcher.gpus_per_node=4 hydra.launcher.tasks_per_node=4
defaults:
  - submitit_slurm
timeout_min: 1440
nodes: 1
gpus_per_node: 1
tasks_per_node: 1
cpus_per_task: 8
mem_gb: 64
partition: null
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
