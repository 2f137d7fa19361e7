# The trained LADY planner of `ckpt_path` (rebuilt from the model config stored in the checkpoint).
name: lady
