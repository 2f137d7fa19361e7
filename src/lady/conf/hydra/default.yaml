# One run dir per run: the stamp is reserved under its parent (exclusive mkdir), so two runs started
# in the same second get <stamp> and <stamp>_1. Under torchrun / SLURM every rank resolves the same
# name (see lady.utils.config.run_stamp), so all ranks write into one directory.
run:
  dir: ${paths.log_dir}/${task_name}/runs/${lady.run_stamp:${paths.log_dir}/${task_name}/runs}
sweep:
  dir: ${paths.log_dir}/${task_name}/multiruns/${lady.run_stamp:${paths.log_dir}/${task_name}/multiruns}
  subdir: ${hydra.job.num}
job:
  chdir: false
job_logging:
  handlers:
    file:
      # Per-rank log files: ranks > 0 never write into rank 0's log.
      filename: ${hydra.runtime.output_dir}/${task_name}${lady.rank_suffix:}.log
