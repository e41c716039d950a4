# dist_mpc: the MPC with a plain distance constraint instead of the HOCBF (penalty: distance).
controller: dist_mpc
formulation: default    # preset: "default" (measured choices) or "literal" (SPEC §4 as written)
w_p: 0.01
w_u: 10.0
d_safe: 0.2
