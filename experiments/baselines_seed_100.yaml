# The VO baselines on the paper seed (results/baselines/seed_100):
#   python lightning_jobs/evaluate.py --config experiments/baselines_seed_100.yaml
controllers: [orca, avocado]
robots: [10, 15, 20, 25]
episodes: 100
seed: paper
gifs: 0
workers: 2
threads: 1
out: results/baselines/seed_100
