# Stage 3 candidate: fine-tune the shipped policy with the detour reference (Formulation.detour,
# now a default) in the loop.
#   python lightning_jobs/train.py --config configs/srl_mpc_detour.yaml --threads 1
# Same as configs/srl_mpc_dsafe.yaml except:
#   init_from    the shipped stage-2 policy.
#   frames       1.3 M (stage 2 peaked after 0.62 M).
#   val_robots   25: at N = 20 the shipped policy already validates at 90 % with the detour, so
#                N = 25 is where checkpoints differ.
#   val_every    100 batches (~208 k frames).
#
# 2 workers × 13 steps × 4 worlds × 20 robots = 2,080 frames and 2 minibatches per PPO batch,
# as when these weights were trained (frames_per_batch then counted per worker: 1000).
# The detour in the loop (the point of this stage).
# Trained before the braking guard existed: keep it off to reproduce the weights.
ppo:
  frames: 1300000
  frames_per_batch: 2000
  minibatch: 1000
  init_log_scale: -1.5
  init_from: srl_mpc_tensordict/checkpoints/srl_mpc.pt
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
  detour: true
  guard: false
run:
  val_every: 100
  val_episodes: 32
  val_robots: 25
  ckpt_every: 20
  out_dir: outputs/train_v5
  name: srl-mpc-detour
