"""Why does a planner stop or leave the road in closed loop? Trace one route plan by plan.

At every plan call it prints the ego status the planner sees (speed, acceleration, driving command),
where its plan puts the ego at 0.5 s and 4 s, where the world's privileged expert would plan from
the same state, and how far the ego is across from its lane's centre, until the route ends:

    python tools/trace_route.py CKPT --family car_following [--route-seed 1000] [--frames inf]
    python tools/trace_route.py CKPT --select confidence    # the classification head's top mode instead
"""

from __future__ import annotations

import argparse
import sys

import torch

from lady.lit.checkpoint import load_planner
from lady.model.lady import SELECTIONS
from lady.sim.lady_planner import LadyPlanner
from lady.sim.runner import RunConfig, drive_route
from lady.sim.synth_world import SynthSimWorld, route_specs


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("ckpt")
    ap.add_argument("--family", default="car_following")
    ap.add_argument("--route-seed", type=int, default=1000)
    ap.add_argument("--frames", default="inf")
    ap.add_argument("--profile", default="tiny")
    ap.add_argument("--blocked-s", type=float, default=10.0, help="standing still this long ends the route")
    ap.add_argument("--select", choices=SELECTIONS, help="override the checkpoint's selection")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    model = load_planner(args.ckpt, select=args.select)
    planner = LadyPlanner(model, frames=args.frames, seed=0)
    spec = route_specs(1, args.route_seed, [args.family], 1)[0]
    world = SynthSimWorld(spec, args.profile)
    plan = planner.plan

    def traced(frame, w=None):
        trajectory = plan(frame, w)
        s, expert = frame["status_feature"].numpy(), world.expert_plan()
        ego = world.world.expert
        across = ego.d - world.world.route.lane_offsets[ego.home_lane]
        p, e = trajectory, expert
        print(
            f"plan {planner._t:3d}  v {s[4]:5.2f} m/s  a {s[6]:5.2f} m/s2  command {int(s[:4].argmax())}  "
            f"plan x(0.5 s) {p[0, 0]:5.2f} (x, y)(4 s) ({p[-1, 0]:6.2f}, {p[-1, 1]:6.2f}) m  "
            f"expert x(0.5 s) {e[0, 0]:5.2f} (x, y)(4 s) ({e[-1, 0]:6.2f}, {e[-1, 1]:6.2f}) m  "
            f"across the lane {across:5.2f} m"
        )
        return trajectory

    planner.plan = traced
    outcome, _ = drive_route(world, planner, 0, spec.seed, config=RunConfig(blocked_s=args.blocked_s))
    print(f"{outcome.status}, route completion {outcome.completion:.1f} %")
    return 0


if __name__ == "__main__":
    sys.exit(main())
