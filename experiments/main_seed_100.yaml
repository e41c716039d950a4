# The main table on the paper seed (results/main/seed_100):
#   python lightning_jobs/evaluate.py --config experiments/main_seed_100.yaml
controllers: [srl_mpc, manual_mpc, rule_mpc, dist_mpc]
robots: [10, 15, 20, 25]
episodes: 100
seed: paper
gifs: 0
workers: 2
threads: 1
out: results/main/seed_100
