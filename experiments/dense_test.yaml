# srl_mpc and manual_mpc beyond the training density on the frozen test family
# (results/adaptation/dense_test_9000):
#   python lightning_jobs/evaluate.py --config experiments/dense_test.yaml
controllers: [srl_mpc, manual_mpc]
robots: [30, 40]
episodes: 100
seed: test
gifs: 0
workers: 2
threads: 1
out: results/adaptation/dense_test_9000
