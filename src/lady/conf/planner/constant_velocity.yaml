# Constant-velocity baseline: keeps the current speed and heading (no history, no weights).
name: constant_velocity
baseline:
  _target_: lady.metrics.ConstantVelocityPlanner
