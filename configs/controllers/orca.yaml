# orca: ORCA through pyrvo, circumscribed discs, holonomic output turned into (v, ω).
controller: orca
neighbor_dist_m: 3.0     # = the sensing range (SPEC §9)
