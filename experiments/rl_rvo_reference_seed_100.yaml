# The reference's pre-trained RL-RVO (make_controller("rl_rvo_reference")) on the paper seed (results/baselines/rl_rvo_reference_seed_100):
#   python lightning_jobs/evaluate.py --config experiments/rl_rvo_reference_seed_100.yaml
controllers: [rl_rvo_reference]
robots: [10, 15, 20, 25]
episodes: 100
seed: paper
gifs: 0
workers: 1
threads: 1
out: results/baselines/rl_rvo_reference_seed_100
