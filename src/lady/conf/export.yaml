# Entry config of `python -m lady.export`: the streaming step (one frame in, the state carried in and
# out, the diffusion noise an input) as ONNX or a torch.export program (docs/export.md).
#   python -m lady.export ckpt_path=outputs/train/runs/<stamp>/checkpoints/last.ckpt out=lady_step.onnx
#   python -m lady.export backbone=gla out=gla_step.onnx          # random weights, model=tiny
#   python -m lady.export ckpt_path=... format=torch_export out=lady_step.pt2
defaults:
  - _self_
  - paths: default
  - hydra: default
  # Without ckpt_path: only model.net.size is read (lady.model.MODEL_CONFIGS[size], random weights).
  - model: tiny
  # Without ckpt_path: backbone rwkv7 | gla | mamba2 | deltanet (transformer's KV cache grows:
  # refused), cross lica | softmax.
  - backbone: rwkv7
  - cross: lica

task_name: export
# A lady.train checkpoint (loaded weights-only); it fixes the model, so model= / backbone= / cross=
# cannot be given with it.
ckpt_path: null
# onnx (a .onnx file, onnxruntime / TensorRT) | torch_export (a .pt2 file, torch.export.load).
format: onnx
# The file to write; null: lady_<backbone>_<cross>_step.onnx|.pt2 in the run dir. The warm state
# goes beside it as <stem>.init_state.onnx|.pt.
out: null
# Seed of the random weights (without ckpt_path).
seed: 0
# ONNX opset, and whether the ONNX graph goes through the exporter's optimiser (constant folding,
# dead-node removal) before it is written.
opset: 18
optimize: true
