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
prepare_cache: null
