# The best fixed λ found on validation (docs/dense_crowds.md) on the frozen test family
# (results/adaptation/fixed_best_test_9000):
#   python lightning_jobs/evaluate.py --config experiments/fixed_best_test.yaml
controllers: [manual_mpc]
w_p: 1.0
w_u: 10.0
d_safe: 0.2
label: _best
robots: [10, 15, 20, 25, 30, 40]
episodes: 100
seed: test
gifs: 0
workers: 1
threads: 1
out: results/adaptation/fixed_best_test_9000
