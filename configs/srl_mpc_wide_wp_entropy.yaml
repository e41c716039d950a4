# Stage 11 of results/srl_mpc/README.md: configs/srl_mpc_wide_wp.yaml (stage 10) with an entropy
# schedule: the entropy coefficient goes linearly from 0.01 at the first frame to 0 at the last
# (TrainConfig.entropy_coeff_final; without it the coefficient stays at 0.01):
#   python lightning_jobs/train.py --config configs/srl_mpc_wide_wp_entropy.yaml --threads 1
ppo:
  frames: 1200000
  frames_per_batch: 2000
  minibatch: 1000
  init_log_scale: -1.5
  init_from: srl_mpc_tensordict/checkpoints/srl_mpc.pt
  kl_to_init: 0.3
  entropy_coeff: 0.01
  entropy_coeff_final: 0.0
collector:
  collector: sync
  num_envs: 2
task:
  n_robots: 25
  mix: "random_polygon:25:25,random_polygon:40:25,circular:20:15,traffic:15:15"
  lambda0_w_p: 0.01
  lambda0_w_u: 10.0
  lambda0_d_safe: 0.2
  lambda_high_w_p: 3.0
reward:
  progress: 1.0
  barrier: fixed
  timeout: 20.0
  stall: 0.1
  world_stall: 0.02
formulation:
  detour: true
  guard: true
  guard_fallback: search
  detour_margin_m: 0.0
  static_d_safe_m: 0.08
run:
  val_every: 100
  val_first: 25
  val_episodes: 12
  val_cells: "random_polygon:40:12,random_polygon:25:12,circular:20:6,traffic:15:12"
  ckpt_every: 20
  out_dir: outputs/train_wide_wp_entropy
  name: srl-mpc-wide-wp-entropy
