# The main table on the frozen test family (results/main/test_9000):
#   python lightning_jobs/evaluate.py --config experiments/main_test.yaml
controllers: [srl_mpc, manual_mpc, rule_mpc, dist_mpc]
robots: [10, 15, 20, 25]
episodes: 100
seed: test
gifs: 0
workers: 2
threads: 1
out: results/main/test_9000
