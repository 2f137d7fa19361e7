# A NAVSIM / DiffusionDrive training cache read as it is (plus LADY's index.json: build it with
# `python -m lady.data.index`). Set data.cache_dir on the command line.
_target_: lady.data.DrivingDataModule
cache_dir: ???
expected_profile: navsim
# gzip reads the NAVSIM cache as it is; for multi-frame training pack it once
# (`python -m lady.data.pack --cache CACHE --out PACKED`) and set data.format=packed data.cache_dir=PACKED.
format: gzip
mode: windows
history_frames: 10
chunk_frames: 10
batch_size: 64
num_workers: 8
pin_memory: true
seed: ${seed}
# NAVSIM's official splits (lady.data.splits): navtrain divided into training and validation by NAVSIM's
# log lists (as its run_training.py does), navtest for test. data.split=navmini data.test_split=null
# takes every stage from one scene filter; data.split=[0.8,0.1,0.1] data.test_split=null is a random log
# split. Read from the devkit on the path, or from split_dir (the scene_filter/ folder) and log_split
# (default_train_val_test_log_split.yaml).
split: navtrain
test_split: navtest
split_dir: null
log_split: null
prepare_cache: null
