# The learned baselines on the frozen test family (results/baselines/learned_test_9000):
#   python lightning_jobs/evaluate.py --config experiments/learned_test.yaml
controllers: [rl_rvo, sarl]
robots: [10, 15, 20, 25]
episodes: 100
seed: test
gifs: 0
workers: 2
threads: 1
out: results/baselines/learned_test_9000
