# orca: ORCA through pyrvo, circumscribed discs, holonomic output turned into (v, ω).
controller: orca
radius_margin_m: 0.1
neighbor_dist_m: 3.0    # = the sensing range (SPEC §9)
max_neighbors: null
time_horizon_s: 0.5
time_horizon_obst_s: 0.5
max_speed_mps: null
static_as: agent
pref_speed_mps: 1.0
slow_radius_m: 1.0
min_speed_mps: 0.05
turn_time_s: 0.2
reset_jump_m: 1.0
