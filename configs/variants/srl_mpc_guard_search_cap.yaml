# srl_mpc_guard_search.yaml with a smaller clearance from parked robots next to the goal:
# within 1 m of its goal a robot keeps min(d_safe, 0.08 m) from stopped robots and obstacle
# parts (static_d_safe_m; 0.15 m by default). In `traffic` the robots left at the end stand
# 0.3-1.5 m from goals that a disc of their radius reaches only with less than 0.1 m to spare
# (lightning_jobs/diagnose.py). Measured on the validation and test families
# (docs/decisions.md, results/adaptation/README.md, "A guard that searches").
controller: srl_mpc
guard_fallback: search
detour_margin_m: 0.0
static_d_safe_m: 0.08
