# Never moves (closed loop only): the lower bound of route completion.
name: stand_still
closed_loop:
  _target_: lady.sim.planners.StandStillPlanner
