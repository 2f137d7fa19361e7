# The built-in synthetic driving world (NAVSIM cache layout, `tiny` profile). The cache is generated
# on first use by `prepare_cache` (lady.synth); its directory name carries the generator
# settings and the world's version (lady.synth.generate.WORLD_VERSION), so changing either writes a
# new cache instead of reusing a stale one.
_target_: lady.data.DrivingDataModule
cache_dir: ${paths.data_dir}/synthetic_${data.expected_profile}_${data.prepare_cache.logs}x${data.prepare_cache.frames_per_log}_seed${data.prepare_cache.seed}_w${lady.synth_world_version:}${lady.recovery_suffix:${data.prepare_cache.recovery}}${lady.recovery_suffix:${data.prepare_cache.mistakes},mis}_${data.format}
expected_profile: tiny
# gzip: NAVSIM's token files; packed: per-log shards (lady.data.pack), same batches, far cheaper
# history windows. The synthetic world writes either directly.
format: gzip
mode: windows
# Training windows whose current frame's future bends (4 s end point more than turn_min_m to either
# side: turns, curves, lane changes) are drawn turn_weight times as often, with replacement (1: plain
# shuffle). Read from every train token's trajectory when the train loader is built.
turn_weight: 1.0
turn_min_m: 2.0
history_frames: 4
chunk_frames: 8
batch_size: 16
num_workers: 0
pin_memory: false
seed: ${seed}
# (train, val, test) fractions of the logs; whole logs per split, so val/test logs are unseen.
split: [0.8, 0.1, 0.1]
prepare_cache:
  _target_: lady.synth.generate
  _partial_: true
  logs: 70
  frames_per_log: 30
  profile: ${data.expected_profile}
  seed: 0
  workers: 2
  format: ${data.format}
  # Share of the logs recorded with recovery samples (the ego put off the expert's path every 3 s, the
  # expert's drive back as the target; lady.synth.generate.simulate). 0: none (the cache name is
  # unchanged); e.g. 0.3 writes a cache named ..._rec0.3 whose other logs are the same as without.
  recovery: 0.0
  # Share of the other logs driven with mistake episodes (braking for nothing, stopping and standing,
  # speeding up; every few seconds), every token's target the expert's drive from its state on a fork
  # of the world (lady.synth.generate.simulate_mistakes). 0: none; e.g. 0.3 writes ..._mis0.3.
  mistakes: 0.0
