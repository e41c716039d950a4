# sarl: SARL's value network with the 81-action one-step lookahead, trained here
# (lightning_jobs/train_baseline.py --algo sarl). null = the value the policy file stores.
controller: sarl
checkpoint: null        # null = the shipped srl_mpc_tensordict/checkpoints/sarl.pt
sensing_range_m: null
max_neighbors: null
v_pref: null
gamma: null
epsilon: 0.0
seed: 0
pref_speed_mps: null    # null = the file's, else 1.0 m/s
slow_radius_m: null     # null = the file's, else 1.0 m
min_speed_mps: 0.05
turn_time_s: 0.2
reset_jump_m: 1.0
