# srl_mpc whose guard, when the MPC's command fails its check, applies the nearest command of
# the increment box that passes it instead of braking (Formulation.guard_fallback: "search"),
# and whose detour plans with no clearance beyond the robot's radius and d_safe
# (detour_margin_m 0). At N = 40 the robots left at the end stand pressed against parked robots,
# their guard rejecting every forward command, or circle round gaps that the detour's margin
# closes (docs/dense_crowds.md). Measured on the validation and test families
# (results/adaptation/README.md, "A guard that searches").
controller: srl_mpc
guard_fallback: search
detour_margin_m: 0.0
