# Fine-tune the shipped policy on a curriculum of densities and scenarios, with the shipped
# controller in the loop, the stall reward of configs/srl_mpc_stall.yaml and a light KL anchor.
#   python lightning_jobs/train.py --config configs/srl_mpc_mix.yaml --threads 1
# Same as configs/srl_mpc_kl.yaml except:
#   mix          random_polygon at N = 25 and 40, circular at N = 20, traffic at N = 15, in
#                turns of 25 / 25 / 15 / 15 batches. Two worlds per turn, so a turn runs at
#                least one whole episode (500 steps) and the end-of-episode deadlocks are seen.
#   kl_to_init   0.3 (stage 6 used 1.0 and hardly moved from the shipped policy).
#   collector    sync: one process, leaving a core for evaluation beside it.
#   validation   N = 40, 12 episodes of family 1000, every 100 batches.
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
  val_first: 50
  val_episodes: 12
  val_robots: 40
  ckpt_every: 20
  out_dir: outputs/train_mix
  name: srl-mpc-mix
