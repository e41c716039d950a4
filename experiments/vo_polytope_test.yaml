# VO-polytope on the frozen test family (results/baselines/vo_polytope_test_9000):
#   python lightning_jobs/evaluate.py --config experiments/vo_polytope_test.yaml
controllers: [vo_polytope]
robots: [10, 15, 20, 25]
episodes: 100
seed: test
gifs: 0
workers: 2
threads: 1
out: results/baselines/vo_polytope_test_9000
