# The best fixed λ found on the validation family (docs/dense_crowds.md): the HOCBF-MPC of
# manual_mpc with w_p at the top of Λ. The learned policy is compared with it.
controller: manual_mpc
w_p: 1.0
w_u: 10.0
d_safe: 0.2
