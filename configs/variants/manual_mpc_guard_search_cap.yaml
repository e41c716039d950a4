# manual_mpc (the paper's fixed λ, (0.01, 10, 0.2)) with the options of
# srl_mpc_guard_search_cap.yaml, so that srl_mpc is compared with manual_mpc under the same
# formulation (results/adaptation/README.md, "A guard that searches").
controller: manual_mpc
guard_fallback: search
detour_margin_m: 0.0
static_d_safe_m: 0.08
