# The VO baselines on the frozen test family (results/baselines/test_9000):
#   python lightning_jobs/evaluate.py --config experiments/baselines_test.yaml
controllers: [orca, avocado]
robots: [10, 15, 20, 25]
episodes: 100
seed: test
gifs: 0
workers: 2
threads: 1
out: results/baselines/test_9000
