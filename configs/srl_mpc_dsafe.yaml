# Stage 2 of the shipped policy: lets it use d_safe.
#   python lightning_jobs/train.py --config configs/srl_mpc_dsafe.yaml
# Same as configs/srl_mpc_manual_init.yaml (but val_every 150, own out_dir/run_name), plus:
#   init_from       start from the stage-1 policy (srl_mpc_manual_init.yaml, kept in results/).
#   reward_barrier  "fixed": the safety log-barrier measures against 0.2 m, not the robot's own
#                   d_safe. With the paper's "own" barrier a larger d_safe is penalised by itself,
#                   and the first policy never left d_safe = 0.2 m, although a constant 0.3 m
#                   removes the collisions at N = 20/25 (and adds stalls): a real trade-off.
#   reward_timeout  -20 when a training robot times out, so the stalls a large d_safe causes are
#                   not free truncations (the remaining time is not observed, so GAE credits
#                   this mostly to the last steps before the limit).
#
# 2 workers × 13 steps × 4 worlds × 20 robots = 2,080 frames and 2 minibatches per PPO batch,
# as when these weights were trained (frames_per_batch then counted per worker: 1000).
# Trained before the detour existed: keep it off to reproduce the shipped weights.
# Trained before the braking guard existed: keep it off to reproduce the weights.
ppo:
  frames_per_batch: 2000
  minibatch: 1000
  init_log_scale: -1.5
  init_from: results/srl_mpc/stage1/policy.pt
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
  barrier: fixed
  timeout: 20.0
formulation:
  detour: false
  guard: false
run:
  val_every: 150
  val_episodes: 32
  val_robots: 20
  ckpt_every: 20
  out_dir: outputs/train_v3
  name: srl-mpc-dsafe
