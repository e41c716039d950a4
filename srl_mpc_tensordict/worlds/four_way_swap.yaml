# Four robots of different convex footprints swap sides of the 10 x 10 m workspace: each starts
# on one side, facing the centre, and drives to the opposite side; a small square obstacle part
# stands north of the centre, on the path of the north-south pair.
#
#   make_env(str(srl_mpc_tensordict.worlds.path("four_way_swap")))
#
# start: [x, y, theta] (world frame, m and rad); goal: [x, y]; footprint: body-frame vertices,
# counter-clockwise and strictly convex (x ahead of the robot). obstacles: convex world-frame parts.
robots:
  - # square, 0.4 m side (circumradius 0.28 m): west -> east
    start: [1.0, 5.0, 0.0]
    goal: [9.0, 5.0]
    footprint: [[-0.2, -0.2], [0.2, -0.2], [0.2, 0.2], [-0.2, 0.2]]
  - # triangle (circumradius 0.30 m): east -> west
    start: [9.0, 5.0, 3.1416]
    goal: [1.0, 5.0]
    footprint: [[0.3, 0.0], [-0.15, 0.2598], [-0.15, -0.2598]]
  - # pentagon (circumradius 0.25 m): south -> north
    start: [5.0, 1.0, 1.5708]
    goal: [5.0, 9.0]
    footprint: [[0.25, 0.0], [0.0773, 0.2378], [-0.2023, 0.1469], [-0.2023, -0.1469],
                [0.0773, -0.2378]]
  - # thin rectangle, 0.56 x 0.16 m (circumradius 0.29 m): north -> south
    start: [5.0, 9.0, -1.5708]
    goal: [5.0, 1.0]
    footprint: [[-0.28, -0.08], [0.28, -0.08], [0.28, 0.08], [-0.28, 0.08]]
obstacles:
  - [[4.7, 6.2], [5.3, 6.2], [5.3, 6.8], [4.7, 6.8]]  # 0.6 m square centred at (5, 6.5)
