"""Every tensordict key of the public contract (SPEC §8), named once.

Group ``"agents"``; batch ``(*env_batch, n_robots)``. T = horizon, K = neighbours, V = max polygon
vertices.
"""

AGENTS = "agents"

STATE = (AGENTS, "state")  # (3,) x, y [m], theta [rad]
VELOCITY = (AGENTS, "velocity")  # (2,) last applied v [m/s], omega [rad/s]
GOAL = (AGENTS, "goal")  # (2,) goal x, y [m]
START = (AGENTS, "start")  # (2,) start x, y [m] (reference path origin)
FOOTPRINT = (AGENTS, "footprint")  # (V, 2) body-frame CCW vertices [m]
ARRIVED = (AGENTS, "arrived")  # (1,) bool
COLLIDED = (AGENTS, "collided")  # (1,) bool
ACTIVE = (AGENTS, "active")  # (1,) bool: neither arrived nor stopped

NOMINAL_STATES = (AGENTS, "nominal", "states")  # (T+1, 3)
NOMINAL_CONTROLS = (AGENTS, "nominal", "controls")  # (T, 2)
REFERENCE_STATES = (AGENTS, "reference", "states")  # (T, 3) for k = 1..T
REFERENCE_CONTROLS = (AGENTS, "reference", "controls")  # (T, 2) for k = 0..T-1

GSF_NEIGHBOR = (AGENTS, "gsf", "neighbor")  # (K,) int64, -1 = padding
GSF_DIRECTION = (AGENTS, "gsf", "direction")  # (K, T, 2) unit, neighbour -> ego
GSF_DISTANCE = (AGENTS, "gsf", "distance")  # (K, T) [m], >= 0 (signed < 0 on overlap)
GSF_STATIC = (AGENTS, "gsf", "static")  # (K,) bool, neighbour is a stopped robot or obstacle part
NEAREST_DISTANCE = (AGENTS, "nearest_distance")  # (1,) current distance to nearest object [m]

OBS_GSF = (AGENTS, "observation", "gsf")  # (3, K, T)
OBS_SELF = (AGENTS, "observation", "self")  # (4,) v, w_p, w_u, d_safe

MPC_PARAMS = (AGENTS, "mpc_params")  # (3,) w_p, w_u, d_safe [m]
DELTA_PARAMS = (AGENTS, "delta_params")  # (3,) policy output
ACTION = (AGENTS, "action")  # (2,) v [m/s], omega [rad/s]
PLAN_STATES = (AGENTS, "plan", "states")  # (T+1, 3)
PLAN_CONTROLS = (AGENTS, "plan", "controls")  # (T, 2)
MPC_STATUS = (AGENTS, "mpc_status")  # (1,) int64: 0 ok, 1 fallback (solver failure / non-finite)
GUARD = (AGENTS, "guard")  # (1,) bool: the braking guard replaced the MPC's command (ours)

REWARD = (AGENTS, "reward")
DONE = (AGENTS, "done")
TERMINATED = (AGENTS, "terminated")
TRUNCATED = (AGENTS, "truncated")
RESET = (AGENTS, "_reset")

OBSTACLE_VERTICES = ("obstacles", "vertices")  # (*env_batch, M, V, 2) world frame
