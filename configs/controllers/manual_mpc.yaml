# manual_mpc: the HOCBF-MPC with a fixed λ (paper Table evaluation_parameters).
#   make_controller("manual_mpc") == controller_from_file("configs/controllers/manual_mpc.yaml")
controller: manual_mpc
formulation: default    # preset: "default" (measured choices) or "literal" (SPEC §4 as written)
w_p: 0.01    # position weight
w_u: 10.0    # input weight
d_safe: 0.2    # safety distance [m]
