# rule_mpc: fixed λ that switches to (1.0, 0.1, 0.2 m) while a robot is stuck (SPEC §6).
controller: rule_mpc
formulation: default
w_p: 0.01                # base λ
w_u: 10.0
d_safe: 0.3
