# The expert's 2 Hz plans sent through the tracking controller every other planner uses (closed loop
# only): what tracking costs.
name: expert_tracked
closed_loop:
  _target_: lady.sim.planners.ExpertPlanner
  tracked: true
