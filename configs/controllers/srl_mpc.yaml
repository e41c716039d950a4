# srl_mpc: the learned λ policy (shipped weights) → ParameterUpdate → SRLMPCModule → guard.
# The formulation is the one stored in the checkpoint unless given.
controller: srl_mpc
checkpoint: null    # null = the shipped policy (srl_mpc_tensordict/checkpoints/srl_mpc.pt)
