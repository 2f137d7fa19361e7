# Entry config of `python -m lady.evaluate`: open-loop scores on the test logs by inference history
# length, with Best-of-N and per-scenario-family scores.
#   python -m lady.evaluate ckpt_path=outputs/train/runs/<stamp>/checkpoints/last.ckpt
#   python -m lady.evaluate ckpt_path=... eval.frames=[1,4,6,8,10,12,15,20,inf]
#   python -m lady.evaluate ckpt_path=... data=navsim data.cache_dir=/data/navsim_cache
#   python -m lady.evaluate planner=constant_velocity         # a baseline, same logs and files
# Without a data override the test logs are those of the checkpoint's own training run
# (<run>/.hydra/config.yaml); `data=` or any `data.*` override replaces that.
defaults:
  - _self_
  - paths: default
  - hydra: default
  - data: synthetic
  - planner: lady

task_name: evaluate
# The score: pdms (NAVSIM v1.1's PDMS) or epdms (NAVSIM v2's EPDMS and its terms; needs metric records of
# version 3, i.e. a cache written by the current lady.synth). Sets metrics.scorer.version.
metric: pdms
# The training checkpoint of planner=lady (required for it; ignored by the baselines).
ckpt_path: null
seed: 0
device: cpu

eval:
  # History lengths N. N <= the training window: zero-padded window; longer: a sliding N-frame window
  # streamed from the warm state; inf: the state carried from the start of each log.
  frames: [1, 4, 6, 8, 10, 12, 15, 20, inf]
  split: test
  # Windows per parallel call (memory grows with batch_size x N frames at NAVSIM resolution).
  batch_size: 8
  # Frames per call when a log is streamed.
  stream_chunk: 16
  # Evaluate only the first max_logs logs of the split (null: all).
  max_logs: null
  # Which of LADY's candidates is the plan: null (the checkpoint's `select`), score (the highest
  # predicted PDMS / EPDMS), confidence (the classification head's top mode) or hybrid (the sum of the log
  # imitation probability and the log predicted PDMS). Best-of-N is the same.
  select: null
  # Seed of the diffusion noise, drawn per (log, frame, candidate): a frame's plan does not depend on
  # which other frames or history lengths are evaluated with it.
  seed: 0

# The scorer's metric collection: PDMS and sub-scores, Best-of-N, ADE/FDE, per scenario family, each
# with a 95 % bootstrap-over-logs interval (ci_lo/<key>, ci_hi/<key>; lady.eval.bootstrap).
# The scorer is the training default (no LQR tracker; see docs/metrics.md).
metrics:
  _target_: lady.eval.bootstrap.LogBootstrapMetrics
  _partial_: true
  resamples: 1000
  level: 0.95
  scorer:
    _target_: lady.metrics.PDMScorer
    tracker: none
