# Success-rate floors for `ci/run_robustness.sh EPISODES OUT --check` (lightning_jobs/robustness.py).
#
# A cell fails when its success % < paper - tolerance. `paper` is the paper's robustness table
# (SPEC §7: srl_mpc, N = 15, random_polygon, seed 100, 100 episodes). The tolerances hold at
# `reference_episodes`; with fewer episodes the job widens each by the growth of two binomial
# standard deviations, 2·100·sqrt(p(1-p))·(1/sqrt(E) - 1/sqrt(reference_episodes)) points.
#
# Tolerance rationale (points of success %):
#   8  flat cells at 98-100 %: 2 binomial σ at 100 episodes is ≤ 3 points; +5 for our
#      re-implementation (solver, GSF and world-sampling differences from the paper's code).
#   20 transition cells (noise 0.05 / 0.1 m, action delay 2): success falls steeply with the
#      level there, so a small difference in how the perturbation is modelled (per-observer noise
#      on the neighbour polygons; a FIFO of applied controls) moves it by tens of points; 2
#      binomial σ alone is 8-10 points.
#   = paper for the collapsed cells (noise 0.2 m, action delay 3, 5): the floor is 0, the cell is
#      reported but cannot fail (no lower bound is meaningful at 0-2 %).
reference_episodes: 100
controllers:
  srl_mpc:
    noise:
      0.0:  {paper: 98,  tolerance: 8}
      0.02: {paper: 100, tolerance: 8}
      0.05: {paper: 83,  tolerance: 20}
      0.1:  {paper: 40,  tolerance: 20}
      0.2:  {paper: 1,   tolerance: 1}
    action_delay:
      0: {paper: 98, tolerance: 8}
      1: {paper: 99, tolerance: 8}
      2: {paper: 82, tolerance: 20}
      3: {paper: 2,  tolerance: 2}
      5: {paper: 0,  tolerance: 0}
    param_delay:
      0: {paper: 98,  tolerance: 8}
      1: {paper: 98,  tolerance: 8}
      2: {paper: 100, tolerance: 8}
      3: {paper: 99,  tolerance: 8}
      5: {paper: 100, tolerance: 8}
