# vo_polytope: velocity obstacles of the polygon footprints (sampled velocity grid).
controller: vo_polytope
neighbor_dist_m: 3.0
