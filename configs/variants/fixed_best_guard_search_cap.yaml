# The best fixed λ (1.0, 10, 0.2) with the options of srl_mpc_guard_search_cap.yaml, so that
# the learned λ is compared with the strongest constant under the same formulation.
controller: manual_mpc
w_p: 1.0
w_u: 10.0
d_safe: 0.2
guard_fallback: search
detour_margin_m: 0.0
static_d_safe_m: 0.08
