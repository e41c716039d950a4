# rl_rvo: RL-RVO's actor on the RVO features, trained here
# (lightning_jobs/train_baseline.py --algo rl_rvo). null = the value the policy file stores.
controller: rl_rvo
checkpoint: null        # null = the shipped srl_mpc_tensordict/checkpoints/rl_rvo.pt
sensing_range_m: null
keep: null
acceleration: 1.0       # the test-time command v + a (training: v + 0.5 a)
radius_exp_m: null      # the observation's conventions (rl_rvo.rvo_inputs); null = the file's
order: null
decimals: null
deterministic: true
seed: 0
pref_speed_mps: null    # the desired velocity; null = the file's, else 1.0 m/s
slow_radius_m: null     # null = the file's, else 1.0 m
min_speed_mps: 0.05
turn_time_s: 0.2
reset_jump_m: 1.0
