# Entry config of `python -m lady.simulate`: closed loop on synthetic routes, scored with
# Bench2Drive's metrics (driving score, success rate, efficiency, comfort, five abilities).
#   python -m lady.simulate ckpt_path=outputs/train/runs/<stamp>/checkpoints/last.ckpt sim.frames=[1,10,inf]
#   python -m lady.simulate planner=expert sim.routes=10                # the upper bound
#   python -m lady.simulate planner=constant_velocity                   # the baseline
#   python -m lady.simulate ckpt_path=... sim.planners=[expert,constant_velocity,lady]   # one table
defaults:
  - _self_
  - paths: default
  - hydra: default
  - planner: lady

task_name: simulate
# The training checkpoint of planner=lady (required for it; ignored by the others).
ckpt_path: null
device: cpu
# Seeds the diffusion noise of every plan (with the route and frame index).
seed: 0

sim:
  # Planners driven on the same routes, written into one table; null: just `planner`.
  # Names: the files of conf/planner with a `closed_loop` block (lady, expert, expert_tracked,
  # constant_velocity, stand_still); each is built from that block's _target_.
  planners: null
  # LADY's history modes: 1 (no history), N (the last N frames recomputed each plan: zero-padded
  # window when N <= the training window, else streamed from the warm state), inf (state carried
  # over the whole route).
  frames: [1, 10, inf]
  # The route set: route i has seed route_seed + i and cycles through `families`
  # (families_per_route > 1 chains that many scenario segments in one route).
  routes: 5
  route_seed: 1000
  families: [merging, overtaking, emergency_brake, give_way, traffic_light]
  families_per_route: 1
  # Which of LADY's candidates a plan takes: null (the checkpoint's `select`), score (the highest
  # predicted PDMS / EPDMS of the score head), confidence (the classification head's top mode) or hybrid
  # (the sum of the log imitation probability and the log predicted PDMS).
  select: null
  # Sensor resolution profile; null: the one matching the checkpoint's camera size (else tiny).
  profile: null
  # Loop and termination rules (lady.sim.runner.RunConfig).
  plan_every: 5          # 10 Hz ticks per plan (2 Hz planner)
  blocked_s: 60.0        # standing still this long ends the route
  deviation_m: 15.0      # this far from the route centerline ends the route
  min_route_speed: 2.0   # time budget = route length / min_route_speed + extra_time_s
  extra_time_s: 30.0
  # A bird's-eye GIF of route `gif_route` per planner (closed_loop_<planner>.gif), every `gif_every` ticks.
  gif: true
  gif_route: 0
  gif_every: 2
