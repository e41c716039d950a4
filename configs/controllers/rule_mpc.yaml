# rule_mpc: fixed λ that switches to (1.0, 0.1, 0.2 m) while a robot is stuck (SPEC §6).
controller: rule_mpc
formulation: default    # preset: "default" (measured choices) or "literal" (SPEC §4 as written)
w_p: 0.01    # base λ
w_u: 10.0
d_safe: 0.3
patience: 10
hold: 10
speed_threshold_mps: 0.05
jump_m: 1.0
