# Fine-tune the shipped policy with the shipped controller in the loop, anchored to it by a KL
# penalty (ppo.kl_to_init), against the drift to low w_u of every earlier fine-tune.
#   python lightning_jobs/train.py --config configs/srl_mpc_kl.yaml --threads 1
# Same as configs/srl_mpc_stall.yaml except:
#   kl_to_init   1.0: KL(π_θ ‖ π_shipped) per frame, added to the PPO loss.
#   frames       0.6 M, validated every 50 batches (100 k frames).
ppo:
  frames: 600000
  frames_per_batch: 2000
  minibatch: 1000
  init_log_scale: -1.5
  init_from: srl_mpc_tensordict/checkpoints/srl_mpc.pt
  kl_to_init: 1.0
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
  val_every: 50
  val_first: 25
  val_episodes: 24
  val_robots: 30
  ckpt_every: 20
  out_dir: outputs/train_kl
  name: srl-mpc-kl
