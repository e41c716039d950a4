"""Where the robots of timed-out episodes are stuck (docs/reproduction.md section 8).

    python results/srl_mpc/diagnose_timeouts.py N FIRST_EPISODE END_EPISODE SEED [field=value ...]

Runs the shipped srl_mpc (default formulation, plus any Formulation fields given) on
``random_polygon`` worlds of that seed and prints, for every robot still driving when its
episode ends: distance to its goal, circumscribed radius, λ = (w_p, w_u, d_safe), last
(v, ω), the distance to the nearest parked robot, the distance from its goal point to the
nearest parked footprint and how many parked robots lie within 1 m of its goal (shapely).
Use validation seeds (1000, 2000), not seed 100.
"""
import ast
import sys

import numpy as np
import shapely
import torch

from srl_mpc_tensordict.controllers import make_controller
from srl_mpc_tensordict.envs import make_env
from srl_mpc_tensordict.evaluation.runner import run_episodes
from srl_mpc_tensordict.geometry import to_world

torch.set_num_threads(1)
n, e0, e1, seed = (int(a) for a in sys.argv[1:5])
fields = {k: ast.literal_eval(v) for k, v in (a.split("=", 1) for a in sys.argv[5:])}
ctrl = make_controller("srl_mpc", **fields)
env = make_env("random_polygon", n_robots=n, num_envs=16, seed=seed, **ctrl.env_kwargs())
base = env.base_env
print("ep robot d_goal r_foot w_p w_u d_safe v w d_parked goal_to_parked parked_within_1m")
for start in range(e0, e1, 16):
    recs, _, _ = run_episodes(ctrl, env, list(range(start, min(start + 16, e1))))
    world_v = to_world(base._foot, base._state).numpy()
    for w, rec in enumerate(recs):
        arrived, collided = base._arrived[w].numpy(), base._collided[w].numpy()
        polys = [shapely.Polygon(p) for p in world_v[w]]
        parked = [j for j in range(n) if arrived[j]]
        for i in np.nonzero(~arrived & ~collided)[0]:
            goal = shapely.Point(base._goal[w, i].numpy())
            d_goal = float(np.linalg.norm(base._state[w, i, :2] - base._goal[w, i]))
            d_parked = min([polys[i].distance(polys[j]) for j in parked] or [np.inf])
            g_parked = min([goal.distance(polys[j]) for j in parked] or [np.inf])
            near = sum(goal.distance(polys[j]) < 1.0 for j in parked)
            lam = base.perceiver.params[w, i].tolist()
            v, om = base._vel[w, i].tolist()
            print(rec["episode"], i, f"{d_goal:.2f} {float(base._foot[w, i].norm(dim=-1).max()):.2f} "
                  f"{lam[0]:.2f} {lam[1]:.2f} {lam[2]:.2f} {v:.2f} {om:.2f} {d_parked:.2f} "
                  f"{g_parked:.2f} {near}", flush=True)
