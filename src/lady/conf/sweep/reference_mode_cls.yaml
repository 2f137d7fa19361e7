# @package _global_
# The mode-classification table of docs/results.md ("Four more levers"): mistake logs (30 %) and turn-weighted
# sampling, the decoder's mode classifier trained with DiffusionDrive's focal loss or Hydra-MDP's soft
# cross-entropy, two seeds, scored in closed loop with the classification head's pick.
#   python -m lady.train --multirun sweep=reference_mode_cls
#   python -m lady.report outputs/sweep_reference_mode_cls/multiruns/<stamp> --evaluate --simulate \
#       --sim-arg sim.select=confidence --sim-arg sim.routes=21 --sim-arg "sim.families=[car_following,merging,\
#       overtaking,emergency_brake,give_way,traffic_light,lead_braking]" --eval-arg eval.select=confidence
defaults:
  - override /experiment: synth_reference
task_name: sweep_reference_mode_cls
data:
  # one split for every seed (the model seed varies), as the runs of the table
  seed: 0
  turn_weight: 4.0
  prepare_cache:
    recovery: 0.0
    mistakes: 0.3
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      model.net.cls_loss: focal,soft_ce
      seed: 0,1
