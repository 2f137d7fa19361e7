# Entry config of `python -m lady.benchmark`: per-frame latency and peak memory against history
# length for LADY (streaming, recompute, softmax cross) and a multi-frame transformer baseline
# (recompute, KV cache), every model in one process and one run.
#   python -m lady.benchmark                          # model=tiny on CPU
#   python -m lady.benchmark model=paper frames=[1,10,30,50]
#   python -m lady.benchmark model=paper device=cuda dtype=bfloat16
defaults:
  - _self_
  - paths: default
  - hydra: default
  # Only model.net.size is read: the registry entry lady.model.MODEL_CONFIGS[size] is benchmarked.
  - model: tiny

task_name: benchmark
seed: 0

# cpu | cuda | cuda:<i>. On CUDA timing uses CUDA events and memory torch.cuda.max_memory_allocated.
device: cpu
# float32 | bfloat16 | float16 (the weights and inputs are cast; states keep the model's dtypes).
dtype: float32
# torch.set_num_threads for the whole run (a fixed thread count makes CPU numbers comparable);
# null keeps torch's default.
threads: 1
# LADY_KERNELS for the mixers: auto (FLA on CUDA when installed) | torch | fla.
kernels: auto

# History lengths N: the timed call is the N-th frame.
frames: [1, 10, 30, 50, 100]
# Untimed calls before the timed ones, per model and N.
warmup: 3
# Timed calls per model and N (median and p90 are reported).
repeats: 10
# Frames per call when the state absorbs the N - 1 history frames before timing.
absorb_chunk: 10
# Training window of the benchmarked planners; sets the warm init_state (T_train - 1 zero frames).
history_frames: 10

# LADY's streaming step exported to ONNX (lady.export) and run by onnxruntime: rows (variant,
# onnxruntime) timed interleaved with the same step in PyTorch. Needs the 'export' extra; the export
# itself takes minutes on a CPU. CPU and float32 only.
onnxruntime:
  enabled: false
  variant: lady

# name -> planner and the modes it is timed in (streaming / kv_cache: one frame with a carried state;
# recompute: the whole N-frame window in one parallel call).
variants:
  lady:
    backbone: rwkv7
    cross: lica
    modes: [streaming, recompute]
  lady_softmax_cross:
    backbone: rwkv7
    cross: softmax
    modes: [streaming]
  # Transfuser-MF / DiffusionDrive-MF style: softmax attention over the frames' tokens and softmax
  # cross-attention in the decoder.
  transformer_mf:
    backbone: transformer
    cross: softmax
    modes: [recompute, kv_cache]
