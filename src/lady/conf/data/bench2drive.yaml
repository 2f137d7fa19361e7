# Bench2Drive-shaped long routes streamed in order, one route per batch row, cut into consecutive
# chunks: training carries the recurrent state across chunks (truncated back-propagation) and resets
# it at each route's first chunk. Default: synthetic routes generated on first use; for an existing
# route cache set data.cache_dir=... data.prepare_cache=null.
_target_: lady.data.DrivingDataModule
cache_dir: ${paths.data_dir}/synthetic_routes_${data.expected_profile}_${data.prepare_cache.routes}x${data.prepare_cache.frames_per_route}_seed${data.prepare_cache.seed}_w${lady.synth_world_version:}_${data.format}
expected_profile: tiny
format: gzip  # or packed (lady.data.pack); the synthetic routes are written in either
mode: routes
# Frames per window are the chunk here; history_frames only sets the model's warm state.
history_frames: 1
chunk_frames: 8
batch_size: 4
num_workers: 0
pin_memory: false
seed: ${seed}
split: [0.6, 0.2, 0.2]
prepare_cache:
  _target_: lady.synth.generate
  _partial_: true
  logs: 0
  routes: 10
  frames_per_route: 120
  profile: ${data.expected_profile}
  seed: 0
  workers: 2
  format: ${data.format}
