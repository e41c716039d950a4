# RL-RVO in our env (python lightning_jobs/train_baseline.py --algo rl_rvo).
# rl_rvo_nav's values except where noted.
stage1_scenario: circular
stage1_robots: 4
stage1_frames: 200000   # ours: the reference 500000; our budget
scenario: random_polygon
n_robots: 10
stage2_frames: 3000000  # ours: the reference 10^7; our budget (about 75 min on one core)
num_envs: 8
frames_per_batch: 4000
epochs: 4
minibatch: 1000
gamma: 0.99
gae_lambda: 0.97
clip_epsilon: 0.2
lr_policy: 0.0003       # ours: the reference 4e-6 moves too little in 1/8 of its frames
lr_value: 0.001         # ours: the reference 5e-5, likewise
max_grad_norm: 1.0
acceleration: 0.5
sensing_range_m: 3.0    # SPEC §9 (the reference's neighbour region: 4 m)
keep: 5
collision_reward: 0.0
arrival_reward: 0.0
radius_exp_m: 0.1       # the reference's observation conventions (rl_rvo.rvo_inputs)
order: urgent_last
decimals: 2
pref_speed_mps: 1.5     # the reference's desired velocity: vel_max straight at the goal
slow_radius_m: 0.0
seed: 0
val_every: 50           # PPO batches
val_episodes: 16
val_robots: 15
val_seed: 1000
