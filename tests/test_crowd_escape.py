"""``guidance/crowd.py`` and ``Formulation.crowd_escape_steps``: a jammed robot's way out."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
import torch

from srl_mpc_tensordict.config import Formulation
from srl_mpc_tensordict.guidance.crowd import CrowdEscape
from srl_mpc_tensordict.guidance.detour import ParkedDetour
from srl_mpc_tensordict.perception.perceiver import Perceiver, Scene


def _escape(**kw) -> CrowdEscape:
    g = ParkedDetour(1, 1)
    return CrowdEscape(g._grid, g.size, g.lo, g.cell, **kw)


def test_no_object_or_the_goal_cell_keeps_the_goal():
    esc = _escape()
    goal = np.array([8.0, 5.0])
    np.testing.assert_array_equal(esc.aim(np.array([2.0, 5.0]), goal, 0.3, 0.5, np.zeros((0, 2)),
                                          np.zeros(0)), goal)
    np.testing.assert_array_equal(esc.aim(goal + 0.01, goal, 0.3, 0.5, np.array([[5.0, 5.0]]),
                                          np.array([0.3])), goal)
    assert esc.plans == 0


def test_a_robot_walled_in_by_discs_aims_through_the_one_gap_with_clearance():
    """A robot at (5, 5) inside a ring of discs (radius 0.25 m, centres 1.2 m away) with one
    gap, on the side away from its goal. Oracle: shapely. The segment to the aim point keeps
    the needed clearance from every disc (less the grid's half cell), and the aim point lies
    outside the ring's inner edge on the gap's side: the way out goes through the gap, not
    over a disc towards the goal."""
    ang = np.deg2rad(np.arange(0, 360, 20))
    ang = ang[np.abs(((ang - np.pi / 2) + np.pi) % (2 * np.pi) - np.pi) > np.deg2rad(25)]
    centres = np.c_[5 + 1.2 * np.cos(ang), 5 + 1.2 * np.sin(ang)]  # gap at +y
    radii = np.full(len(centres), 0.25)
    pos, goal, radius, need = np.array([5.0, 5.0]), np.array([5.0, 1.0]), 0.2, 0.3
    aim = _escape(lookahead_m=2.0).aim(pos, goal, radius, need, centres, radii)
    discs = shapely.buffer(shapely.points(centres), radii, quad_segs=64)
    seg = shapely.LineString([pos, aim])
    assert shapely.distance(discs, seg).min() >= need - 0.05 - 1e-9
    assert aim[1] > 5.0 + 0.9  # through the gap at +y, away from the goal at −y
    assert abs(aim[0] - 5.0) < 0.5


def test_bad_costs_are_rejected():
    with pytest.raises(ValueError, match="penalty=30"):
        _escape(penalty=30.0, contact_penalty=20.0)
    with pytest.raises(ValueError, match="crowd_escape_steps=5 needs detour"):
        Formulation(detour=False, crowd_escape_steps=5)
    with pytest.raises(ValueError, match="crowd_escape_hold_steps=0"):
        Formulation(crowd_escape_steps=5, crowd_escape_hold_steps=0)


def _scene(pos: np.ndarray, goal: np.ndarray) -> Scene:
    n = len(pos)
    sq = torch.tensor([[0.2, 0.2], [-0.2, 0.2], [-0.2, -0.2], [0.2, -0.2]], dtype=torch.float64)
    state = torch.zeros(1, n, 3, dtype=torch.float64)
    state[0, :, :2] = torch.as_tensor(pos)
    return Scene(state=state, velocity=torch.zeros(1, n, 2, dtype=torch.float64),
                 goal=torch.as_tensor(goal, dtype=torch.float64)[None],
                 start=state[..., :2].clone(), footprint=sq.expand(1, n, 4, 2).clone(),
                 arrived=torch.zeros(1, n, dtype=torch.bool),
                 collided=torch.zeros(1, n, dtype=torch.bool))


def test_a_robot_that_stands_for_w_steps_escapes_for_the_hold_then_counts_afresh():
    """Robot 0 stands still 4 m from its goal, robot 1 drives on: with W = 3 and a hold of 4,
    robot 0 is jammed at its 4th step (3 steps counted, moved 0 m), escapes for 4 steps, and is
    jammed again only after another W steps; robot 1, which moves 0.3 m a step, never is.
    Robot 0's aim point is planned round robot 1 (sensed) on the first step of its hold."""
    w, hold = 3, 4
    p = Perceiver(1, 2, Formulation(crowd_escape_steps=w, crowd_escape_hold_steps=hold,
                                    sensing_range_m=None))
    p.params[..., 2] = 0.1
    goal = np.array([[9.0, 5.0], [5.0, 9.0]])
    flags = []
    for t in range(12):
        sc = _scene(np.array([[5.0, 5.0], [1.0 + 0.3 * t, 2.0]]), goal)
        p.sense(sc)
        esc, aim = p.crowd_escape(sc)
        flags.append(esc[0].tolist())
        if t == w:
            assert torch.isfinite(aim[0, 0]).all() and (aim[0, 0] != 0).any()
    got0 = [f[0] for f in flags]
    assert got0 == [False] * w + [True] * hold + [False] * w + [True, True]
    assert not any(f[1] for f in flags)
    assert p.escape.plans == 2  # one plan per 5 steps of a hold: at steps 3 and 10
