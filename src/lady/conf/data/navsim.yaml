# A NAVSIM / DiffusionDrive training cache read as it is (plus LADY's index.json: build it with
# `python -m lady.data.index`). Set data.cache_dir on the command line.
_target_: lady.data.DrivingDataModule
cache_dir: ???
expected_profile: navsim
mode: windows
history_frames: 10
chunk_frames: 10
batch_size: 64
num_workers: 8
pin_memory: true
seed: ${seed}
# NAVSIM's official splits (lady.data.splits): navtrain divided into training and validation by NAVSIM's
# log lists (as its run_training.py does), navtest for test. A name (data.split=navmini) takes every stage
# from one scene filter. Read from the devkit on the path, or from split_dir (the scene_filter/ folder)
# and log_split (default_train_val_test_log_split.yaml).
split: {train: navtrain, val: navtrain, test: navtest}
split_dir: null
log_split: null
prepare_cache: null
