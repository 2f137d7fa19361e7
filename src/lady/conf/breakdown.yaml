# Entry config of `python -m lady.benchmark breakdown`: the parts of one streaming frame (bare CNN,
# encoder with fusion, context + query decoder, diffusion decoder, the whole plan), timed interleaved.
#   python -m lady.benchmark breakdown                 # model=tiny, rwkv7 x LICA, one thread
#   python -m lady.benchmark breakdown model=paper repeats=5 backbone=gla
defaults:
  - _self_
  - paths: default
  - hydra: default
  # Only model.net.size is read: the registry entry lady.model.MODEL_CONFIGS[size] is timed.
  - model: tiny
  # rwkv7 | gla | mamba2 | deltanet | transformer, and lica | softmax (the config groups, as in train).
  - backbone: rwkv7
  - cross: lica

task_name: breakdown
seed: 0
device: cpu
dtype: float32
# torch.set_num_threads for the run; null keeps torch's default.
threads: 1
# torch.compile (Inductor) every part, the CNN floor too; the compiled plan is checked against the eager
# one (1e-5). On CPU this needs a C++ compiler and takes minutes before the first round.
compile: false
# Inductor options, e.g. {freezing: true} (weights constant-folded and prepacked for inference).
compile_options:
  freezing: true
# Profile every part after timing (three calls each) and report its self time by kind of op
# (convolution, pooling + batch norm, matrix products, the rest) in breakdown.md and breakdown.json.
profile: false
# Untimed rounds, then timed rounds (one call of every part per round).
warmup: 3
repeats: 15
# Training window of the timed planner (sets its warm init_state).
history_frames: 10
