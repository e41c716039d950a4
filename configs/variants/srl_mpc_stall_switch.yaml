# srl_mpc with rule_mpc's stuck switch behind the learned λ (docs/dense_crowds.md: measured on
# the validation family, no gain; off in the shipped controller).
controller: srl_mpc
stall_switch: true
