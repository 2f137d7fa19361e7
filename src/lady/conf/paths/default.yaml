# Project root: LADY_ROOT if set, else the checkout that holds this package (editable install).
root_dir: ${oc.env:LADY_ROOT,${lady.project_root:}}
# Generated caches, anchors (git-ignored).
data_dir: ${paths.root_dir}/data
# Run and multirun directories live here; `tensorboard --logdir outputs/` sees them all.
log_dir: ${paths.root_dir}/outputs
# This run's directory (set by Hydra).
output_dir: ${hydra:runtime.output_dir}
work_dir: ${hydra:runtime.cwd}
