# Constant-velocity baseline (NAVSIM's ConstantVelocityAgent): straight ahead at the current speed
# (no history, no weights).
name: constant_velocity
baseline:
  _target_: lady.metrics.ConstantVelocityPlanner
# The same rule as a closed-loop planner (`python -m lady.simulate planner=constant_velocity`).
closed_loop:
  _target_: lady.sim.planners.ConstantVelocityPlanner
