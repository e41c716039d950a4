# Fine-tune the shipped policy with the shipped controller in the loop (braking guard, detour,
# static cap: the "default" formulation) and a reward that makes stalls cost.
#   python lightning_jobs/train.py --config configs/srl_mpc_stall.yaml --threads 1
# Same as configs/srl_mpc_detour.yaml except:
#   guard            on (the controller that is evaluated).
#   reward_stall     0.1 per step of a robot that has been slower than 0.05 m/s for 1 s.
#   reward_world_stall 0.02 per step to every robot of a world while any robot of it is stalled.
#   n_robots         25, val_robots 30: denser worlds, where the stalls are.
init_from: srl_mpc_tensordict/checkpoints/srl_mpc.pt
frames: 1500000
lambda0_w_p: 0.01
lambda0_w_u: 10.0
lambda0_d_safe: 0.2
reward_progress: 1.0
reward_barrier: fixed
reward_timeout: 20.0
reward_stall: 0.1
reward_world_stall: 0.02
init_log_scale: -1.5
n_robots: 25
num_envs: 4
collector: multisync
workers: 2
# 2 workers × 10 steps × 4 worlds × 25 robots = 2,000 frames, 2 minibatches per PPO batch.
frames_per_batch: 2000
minibatch: 1000
val_robots: 30
val_episodes: 24
val_every: 100
val_first: 50
ckpt_every: 20
out_dir: outputs/train_stall
run_name: srl-mpc-stall
detour: true
guard: true
