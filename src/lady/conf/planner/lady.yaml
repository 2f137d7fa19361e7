# The trained LADY planner of `ckpt_path` (rebuilt from the model config stored in the checkpoint).
# In the closed loop it is built once per `sim.frames` entry, from the loaded model.
name: lady
closed_loop:
  _target_: lady.sim.lady_planner.LadyPlanner
  _partial_: true
