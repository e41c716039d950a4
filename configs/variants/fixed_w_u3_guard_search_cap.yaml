# The best fixed λ on 200 validation episodes a cell with the options of
# srl_mpc_guard_search_cap.yaml: (1.0, 3, 0.2), the highest pooled success of w_u = 1 / 3 / 5 / 10
# at w_p = 1, d_safe = 0.2 over N = 10-40, circular and traffic (docs/dense_crowds.md, "The
# constants on 200 episodes").
controller: manual_mpc
w_p: 1.0
w_u: 3.0
d_safe: 0.2
guard_fallback: search
detour_margin_m: 0.0
static_d_safe_m: 0.08
