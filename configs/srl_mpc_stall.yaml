# Fine-tune the shipped policy with the shipped controller in the loop (braking guard, detour,
# static cap: the "default" formulation) and a reward that makes stalls cost.
#   python lightning_jobs/train.py --config configs/srl_mpc_stall.yaml --threads 1
# Same as configs/srl_mpc_detour.yaml except:
#   guard            on (the controller that is evaluated).
#   reward_stall     0.1 per step of a robot that has been slower than 0.05 m/s for 1 s.
#   reward_world_stall 0.02 per step to every robot of a world while any robot of it is stalled.
#   n_robots         25, val_robots 30: denser worlds, where the stalls are.
#
# 2 workers × 10 steps × 4 worlds × 25 robots = 2,000 frames, 2 minibatches per PPO batch.
ppo:
  frames: 1500000
  frames_per_batch: 2000
  minibatch: 1000
  init_log_scale: -1.5
  init_from: srl_mpc_tensordict/checkpoints/srl_mpc.pt
collector:
  collector: multisync
  workers: 2
  num_envs: 4
task:
  n_robots: 25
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
  val_episodes: 24
  val_robots: 30
  ckpt_every: 20
  out_dir: outputs/train_stall
  name: srl-mpc-stall
