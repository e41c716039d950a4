# srl_mpc whose guard also assumes that a sensed neighbour may park where it stands
# (Formulation.guard_neighbor_parks; docs/dense_crowds.md: the env stops an arriving robot dead,
# which is how the N = 40 collisions came about). Measured on the validation family.
controller: srl_mpc
guard_neighbor_parks: true
