# Stage 10 of results/srl_mpc/README.md: configs/srl_mpc_mix_search.yaml with a wider λ box,
# w_p up to 3 (TrainConfig.lambda_high_w_p; SPEC §5: 1.0). The shipped policy keeps w_p at the
# top of Λ; widened at inference alone, it takes w_p = 3 and collides more. Here it trains with
# the wider box:
#   python lightning_jobs/train.py --config configs/srl_mpc_wide_wp.yaml --threads 1
# Same as configs/srl_mpc_mix_search.yaml except task.lambda_high_w_p 3.0, 1.2 M frames and
# its own out_dir / run name.
ppo:
  frames: 1200000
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
  out_dir: outputs/train_wide_wp
  name: srl-mpc-wide-wp
