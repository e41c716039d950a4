# srl_mpc and manual_mpc in the traffic scenario, N = 15, on the frozen test family
# (results/adaptation/traffic_test_9000):
#   python lightning_jobs/evaluate.py --config experiments/traffic_test.yaml
controllers: [srl_mpc, manual_mpc]
scenario: traffic
robots: [15]
episodes: 100
seed: test
gifs: 0
workers: 2
threads: 1
out: results/adaptation/traffic_test_9000
