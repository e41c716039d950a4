# avocado: AVOCADO (adaptive ORCA), circumscribed discs.
controller: avocado
neighbor_dist_m: 3.0
