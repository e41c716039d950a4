# The best fixed λ found on validation (docs/dense_crowds.md) in the traffic scenario, N = 15,
# on the frozen test family (results/adaptation/traffic_fixed_best_test_9000):
#   python lightning_jobs/evaluate.py --config experiments/traffic_fixed_best_test.yaml
controllers: [manual_mpc]
w_p: 1.0
w_u: 10.0
d_safe: 0.2
label: _best
scenario: traffic
robots: [15]
episodes: 100
seed: test
gifs: 0
workers: 1
threads: 1
out: results/adaptation/traffic_fixed_best_test_9000
