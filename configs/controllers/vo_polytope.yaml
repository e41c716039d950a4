# vo_polytope: velocity obstacles of the polygon footprints (sampled velocity grid).
controller: vo_polytope
margin_m: 0.1
neighbor_dist_m: 3.0
window_mps: 0.5
grid_step_mps: 0.05
penalty_weight: 10.0
max_speed_mps: null
reciprocal: true
pref_speed_mps: 1.0
slow_radius_m: 1.0
min_speed_mps: 0.05
turn_time_s: 0.2
reset_jump_m: 1.0
