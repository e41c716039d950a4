# Stage 9 of results/srl_mpc/README.md (tried, not shipped).
# configs/srl_mpc_mix_val.yaml with the searching guard and the goal-side cap in the loop, so the
# policy trains with the controller of configs/variants/srl_mpc_guard_search_cap.yaml:
#   python lightning_jobs/train.py --config configs/srl_mpc_mix_search.yaml --threads 1
# Same as configs/srl_mpc_mix_val.yaml except:
#   formulation  guard_fallback search, detour_margin_m 0, static_d_safe_m 0.08 (the variant's
#                options; the exported policy files carry them, so evaluating a validated file
#                runs that controller).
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
  guard_fallback: search
  detour_margin_m: 0.0
  static_d_safe_m: 0.08
run:
  val_every: 100
  val_first: 25
  val_episodes: 12
  val_cells: "random_polygon:40:12,random_polygon:25:12,circular:20:6,traffic:15:12"
  ckpt_every: 20
  out_dir: outputs/train_mix_search
  name: srl-mpc-mix-search
