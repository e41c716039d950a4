# VO-polytope on the paper's seed (results/baselines/vo_polytope_seed_100):
#   python lightning_jobs/evaluate.py --config experiments/vo_polytope_seed_100.yaml
controllers: [vo_polytope]
robots: [10, 15, 20, 25]
episodes: 100
seed: paper
gifs: 0
workers: 2
threads: 1
out: results/baselines/vo_polytope_seed_100
