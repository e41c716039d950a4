# The learned baselines on the paper seed (results/baselines/learned_seed_100):
#   python lightning_jobs/evaluate.py --config experiments/learned_seed_100.yaml
controllers: [rl_rvo, sarl]
robots: [10, 15, 20, 25]
episodes: 100
seed: paper
gifs: 0
workers: 2
threads: 1
out: results/baselines/learned_seed_100
