# SRL-MPC training run behind the shipped policy (python lightning_jobs/train.py --config this-file).
# Deviations from the paper's defaults (TrainConfig), each a named option:
#   lambda0_*       robots start from manual_mpc's λ (0.01, 10, 0.2 m) instead of (1, 1, 0.2 m):
#                   the untrained policy (Δλ = 0 at its mode) is then exactly manual_mpc.
#   reward_progress dense progress term (+1 per metre towards the goal): the paper's reward let an
#                   earlier run learn to stall, since timeouts are free truncations.
#   n_robots 20     training world density between the paper's 15 and the hardest test cell (25).
#   collector       2-process MultiSyncCollector (1.6x the in-process collector on 2 cores).
#
# 2 workers × 13 steps × 4 worlds × 20 robots = 2,080 frames and 2 minibatches per PPO batch,
# as when these weights were trained (frames_per_batch then counted per worker: 1000).
# Trained before the detour existed: keep it off to reproduce the shipped weights.
# Trained before the braking guard existed: keep it off to reproduce the weights.
ppo:
  frames_per_batch: 2000
  minibatch: 1000
  init_log_scale: -1.5
collector:
  collector: multisync
  workers: 2
  num_envs: 4
task:
  n_robots: 20
  lambda0_w_p: 0.01
  lambda0_w_u: 10.0
  lambda0_d_safe: 0.2
reward:
  progress: 1.0
formulation:
  detour: false
  guard: false
run:
  val_every: 250
  val_episodes: 32
  val_robots: 20
  ckpt_every: 20
  out_dir: outputs/train_v2
  name: srl-mpc-manual-init
