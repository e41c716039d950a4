# srl_mpc whose guard also assumes that a sensed neighbour may park where it stands
# (Formulation.guard_neighbor_parks; docs/dense_crowds.md: the env stops an arriving robot dead,
# which is how the N = 40 collisions came about). Measured on the validation and test
# families (results/adaptation/README.md): no collisions, about two points less success; off.
controller: srl_mpc
guard_neighbor_parks: true
