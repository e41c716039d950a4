# Stage 8: configs/srl_mpc_mix.yaml, with the checkpoint chosen on four validation cells at once.
#   python lightning_jobs/train.py --config configs/srl_mpc_mix_val.yaml --threads 1
# Same as configs/srl_mpc_mix.yaml except:
#   (the rest, the sync collector included, as stage 7)
#   validation   every 100 batches (first after 25) on four cells of family 1000 (val_cells):
#                random_polygon N = 40 and 25 (12 episodes each), circular N = 20 (6) and
#                traffic N = 15 (12). best_policy.pt is the checkpoint with the highest success
#                over their 42 episodes; stage 7 chose on N = 40 alone and lost in traffic.
ppo:
  frames: 3000000
  frames_per_batch: 2000
  minibatch: 1000
  init_log_scale: -1.5
  init_from: srl_mpc_tensordict/checkpoints/srl_mpc.pt
  kl_to_init: 0.3
collector:
  collector: sync
  num_envs: 2
task:
  n_robots: 25
  mix: "random_polygon:25:25,random_polygon:40:25,circular:20:15,traffic:15:15"
  lambda0_w_p: 0.01
  lambda0_w_u: 10.0
  lambda0_d_safe: 0.2
reward:
  progress: 1.0
  barrier: fixed
  timeout: 20.0
  stall: 0.1
  world_stall: 0.02
formulation:
  detour: true
  guard: true
run:
  val_every: 100
  val_first: 25
  val_episodes: 12
  val_cells: "random_polygon:40:12,random_polygon:25:12,circular:20:6,traffic:15:12"
  ckpt_every: 20
  out_dir: outputs/train_mix_val
  name: srl-mpc-mix-val
