# srl_mpc: the learned λ policy (shipped weights) → ParameterUpdate → SRLMPCModule → guard.
# The formulation is the one stored in the checkpoint unless given.
controller: srl_mpc
checkpoint: null    # null = the shipped policy (srl_mpc_tensordict/checkpoints/srl_mpc.pt)
stall_switch: false    # rule_mpc's stuck switch behind the learned λ (modules.params.StallSwitch)
stall_lambda: [1.0, 0.1, 0.2]    # (w_p, w_u, d_safe) a stuck robot switches to
stall_patience: 10    # steps slower than stall_speed_mps before it switches
stall_hold: 10    # steps it keeps the switched λ once moving again
stall_speed_mps: 0.05    # "stuck": |v| below this [m/s]
