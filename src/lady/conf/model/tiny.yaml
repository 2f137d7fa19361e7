# LADY at CPU size: every part of the paper model, small widths and the `tiny` data resolutions
# (lady.model.MODEL_CONFIGS["tiny"]). Keys under net override that registry entry.
defaults:
  # model/scheduler/: warmup_cosine | plateau (ReduceLROnPlateau on scheduler_monitor)
  - scheduler: warmup_cosine
  - _self_
_target_: lady.lit.LadyModule
net:
  _target_: lady.model.build_lady
  size: tiny
  backbone: ${backbone.name}
  cross: ${cross.name}
  history_frames: ${data.history_frames}
  # K-means anchors of the train split (computed by lady.train when the file is missing).
  anchors: ${anchors.path}
  fused_dropout: ${fsd.fused_dropout}
  status_dropout: ${fsd.status_dropout}
  # The score head's terms and the ranking it selects by follow the teacher's NAVSIM version
  # (v1: NC DAC TTC EP C -> PDMS; v2: NC DAC DDC TLC TTC EP LK HC -> EPDMS without EC).
  score_version: ${model.scorer.version}
  # Each fusion token also reads its own position in the previous frame (TemporalFusion.frame_shift);
  # the streaming state then carries the last frame's tokens too.
  frame_shift: false
  # false: the ego status keeps only the driving command (velocity and acceleration zeroed, in training
  # and inference), so the ego's motion is visible only across frames (a history diagnostic).
  status_kinematics: true
  # LiDAR frames stacked as input channels (multi-sweep LiDAR): 2 = the current histogram and the one
  # before it, so the LiDAR branch's first convolution sees the motion at full resolution; the streaming
  # state then carries the last lidar_sweeps - 1 histograms. 1 = the paper's single-frame input.
  lidar_sweeps: 1
  # The fusions' add-back projections start at zero (each stage the identity at initialisation). false:
  # PyTorch's default init, as every run before this switch (the same scores: docs/results.md,
  # "The fusion's add-back").
  fusion_zero_init: true
  # The camera branch's last map, pooled to camera_tokens, joins the planner's context beside the BEV
  # tokens (ContextEncoder): a direct path from the image's lane markings to the decoder. false: BEV
  # tokens and the status only, as Transfuser.
  camera_context: false
  # The mode classifier's loss: focal (DiffusionDrive: sigmoid focal against the nearest anchor's one-hot)
  # or soft_ce (Hydra-MDP: softmax cross-entropy against softmax(-d² / cls_temperature) over the anchors,
  # d the mean L2 in metres to the GT).
  cls_loss: focal
  cls_temperature: 1.0
optimizer:
  _target_: torch.optim.AdamW
  _partial_: true
  lr: 1e-3
  weight_decay: 1e-4
scheduler_interval: step
# The metric a scheduler that needs one (ReduceLROnPlateau) follows; null for the others.
scheduler_monitor: null
# DiffusionDrive trains its (ImageNet-initialised) image encoder at half the learning rate; here the
# image encoder is the camera branch.
image_encoder_lr_mult: 0.5
image_encoder_key: encoder.camera_branch
# The rule-based PDM scorer: teacher of the score head in training. version: v1 distils NAVSIM v1.1's
# PDMS, v2 NAVSIM v2's EPDMS (needs version-3 metric records); it also sets the score head
# (net.score_version) and the validation metric (model.metrics.scorer.version), the one knob for all three.
scorer:
  _target_: lady.metrics.PDMScorer
  tracker: none
  version: v1
# Validation / test metrics (PDMS and sub-scores, Best-of-N, ADE/FDE, per scenario), one instance
# per loop; scored like the teacher. version: v2 reports NAVSIM v2's EPDMS and its terms instead
# (val/epdms); set on its own, the teacher and the score head stay v1.
metrics:
  _target_: lady.metrics.DrivingMetrics
  _partial_: true
  scorer:
    _target_: lady.metrics.PDMScorer
    tracker: ${model.scorer.tracker}
    version: ${model.scorer.version}
compile: false
