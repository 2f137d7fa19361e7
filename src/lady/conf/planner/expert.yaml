# The synthetic world's privileged expert (closed loop: `python -m lady.simulate planner=expert`).
# Open-loop evaluation has no use for it: the logs' own trajectories are the expert.
name: expert
closed_loop:
  _target_: lady.sim.planners.ExpertPlanner
