# The reference's pre-trained RL-RVO (make_controller("rl_rvo_reference")) on the frozen test family (results/baselines/rl_rvo_reference_test_9000):
#   python lightning_jobs/evaluate.py --config experiments/rl_rvo_reference_test.yaml
controllers: [rl_rvo_reference]
robots: [10, 15, 20, 25]
episodes: 100
seed: test
gifs: 0
workers: 1
threads: 1
out: results/baselines/rl_rvo_reference_test_9000
