# RL-RVO fine-tuned here from the reference's pre-trained policy
# (python lightning_jobs/train_baseline.py --algo rl_rvo --config configs/baselines/rl_rvo_finetune.yaml):
# the weights of checkpoints/rl_rvo_reference.pt, trained on in our worlds (polygons as discs,
# our diff-drive limits) with the reference's reward and observation conventions.
stage1_scenario: circular
stage1_robots: 4
stage1_frames: 0         # the reference's weights have been through its curriculum
scenario: random_polygon
n_robots: 10
stage2_frames: 1200000   # our budget (about 35 min on one core)
num_envs: 8
frames_per_batch: 4000
epochs: 4
minibatch: 1000
gamma: 0.99
gae_lambda: 0.97
clip_epsilon: 0.2
lr_policy: 0.00002       # small steps from a trained policy (the reference: 4e-6)
lr_value: 0.0001         # (the reference: 5e-5)
max_grad_norm: 1.0
acceleration: 0.5
sensing_range_m: 3.0    # SPEC §9 (the reference's neighbour region: 4 m)
keep: 5
collision_reward: 0.0
arrival_reward: 0.0
radius_exp_m: 0.2        # the reference's test-world value, which the controller then reads
order: urgent_last
decimals: 2
pref_speed_mps: 1.5     # the reference's desired velocity: vel_max straight at the goal
slow_radius_m: 0.0
init_from: srl_mpc_tensordict/checkpoints/rl_rvo_reference.pt
seed: 0
val_every: 25           # PPO batches
val_episodes: 16
val_robots: 15
val_seed: 1000
