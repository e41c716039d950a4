# SARL in our env (python lightning_jobs/train_baseline.py --algo sarl).
# CrowdNav's values (crowd_nav/configs/train.config, policy.config) except where noted.
scenario: random_polygon
n_robots: 10            # ours: CrowdNav trains one robot among 5 humans
num_envs: 8
seed: 0
il_episodes: 3000       # robot-episodes of ORCA
il_epochs: 50
il_lr: 0.01
rl_episodes: 1600       # ours: CrowdNav 10000; our budget
epsilon_start: 0.5
epsilon_end: 0.1
epsilon_decay_episodes: 1600   # ours: CrowdNav 4000, scaled with rl_episodes
rl_lr: 0.001
momentum: 0.9
replay_size: 100000
batch_size: 100
train_batches: 25       # ours: CrowdNav 100 per episode; 8,000 steps a round cost 4-5 min here
target_update_episodes: 50
gamma: 0.9
v_pref_mps: 1.0
sensing_range_m: 3.0    # SPEC §9
max_neighbors: 5
val_every: 10           # rounds of 8 worlds
val_episodes: 16
val_robots: 15
val_seed: 1000
