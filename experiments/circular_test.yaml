# srl_mpc and manual_mpc in the circular scenario, N = 20, on the frozen test family
# (results/adaptation/circular_test_9000):
#   python lightning_jobs/evaluate.py --config experiments/circular_test.yaml
controllers: [srl_mpc, manual_mpc]
scenario: circular
robots: [20]
episodes: 100
seed: test
gifs: 0
workers: 1
threads: 1
out: results/adaptation/circular_test_9000
