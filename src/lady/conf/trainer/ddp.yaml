# Multi-GPU / multi-node data parallel. Launch one of:
#   python -m lady.train trainer=ddp trainer.devices=4           # Lightning starts the ranks itself
#   torchrun --nproc-per-node 4 -m lady.train trainer=ddp        # torchrun starts them
#   srun python -m lady.train trainer=ddp trainer.num_nodes=2    # SLURM (ntasks-per-node = devices)
# Every rank writes into one run dir (lady.utils.config.run_stamp); logging is rank-zero only.
# Never combine with --multirun in one process: sweep DDP runs through hydra/launcher=submitit.
defaults:
  - gpu
  - _self_
strategy: ddp
devices: auto
num_nodes: 1
sync_batchnorm: true
use_distributed_sampler: true
