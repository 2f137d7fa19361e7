# A NAVSIM / DiffusionDrive training cache read as it is (plus LADY's index.json: build it with
# `python -m lady.data.index`). Set data.cache_dir on the command line.
_target_: lady.data.DrivingDataModule
cache_dir: ???
expected_profile: navsim
# gzip reads the NAVSIM cache as it is; for multi-frame training pack it once
# (`python -m lady.data.pack --cache CACHE --out PACKED`) and set data.format=packed data.cache_dir=PACKED.
format: gzip
mode: windows
# Training windows whose current frame's future bends (4 s end point more than turn_min_m to either
# side: turns, curves, lane changes) are drawn turn_weight times as often, with replacement (1: plain
# shuffle). Read from every train token's trajectory when the train loader is built.
turn_weight: 1.0
turn_min_m: 2.0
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
