"""Habitat measures on hand-computed cases: straight path, collision path, stopping short,
never stopping; plus one real episode in a box room through EpisodeSim."""

import math

import numpy as np
import pytest

from edgenav.env.episodes import Episode, EpisodeSim
from edgenav.env.geodesic import NavGrid
from edgenav.env.metrics import Measurements
from edgenav.env.scene import MOVE_FORWARD, STOP, TURN_LEFT, Scene, yaw_to_quaternion
from edgenav.errors import EdgeNavError


class Walker:
    """A NavState whose goal distance is the straight distance to a point (hand-computable)."""

    def __init__(self, start, goal):
        self.position, self.goal = start, goal
        self.is_stop_called, self.collided = False, False
        self.m = Measurements()
        self.m.reset(self)

    def distance_to_goal(self):
        return math.dist(self.position, self.goal)

    def go(self, position, collided=False, stop=False):
        self.position, self.collided, self.is_stop_called = position, collided, stop
        self.m.update(self)
        return self.m.as_dict()


def test_straight_path_to_the_goal():
    w = Walker((0.0, 0.0), (0.0, -1.0))
    for k in range(1, 5):
        m = w.go((0.0, -0.25 * k))
    assert m["success"] == 0.0 and m["spl"] == 0.0  # at the goal but no STOP yet
    m = w.go((0.0, -1.0), stop=True)
    assert m == {
        "distance_to_goal": 0.0,
        "success": 1.0,
        "spl": 1.0,
        "soft_spl": 1.0,
        "num_steps": 5,
        "collisions": 0,
    }


def test_collision_path_counts_only_the_displacement_made():
    # d0 = 1.0. Moves: 0.25 (free), 0.10 (collided, shortened), 0 (collided), then a detour
    # of 0.25 sideways and 0.75 back: p = 0.25 + 0.10 + 0 + 0.25 + hypot(0.25, 0.65).
    w = Walker((0.0, 0.0), (0.0, -1.0))
    w.go((0.0, -0.25))
    w.go((0.0, -0.35), collided=True)
    w.go((0.0, -0.35), collided=True)
    w.go((0.25, -0.35))
    m = w.go((0.0, -1.0), stop=True)
    p = 0.25 + 0.10 + 0.0 + 0.25 + math.hypot(0.25, 0.65)
    assert m["collisions"] == 2 and m["num_steps"] == 5
    assert m["success"] == 1.0
    assert m["spl"] == pytest.approx(1.0 / p)
    assert m["soft_spl"] == pytest.approx(1.0 / p)


def test_stopping_short():
    w = Walker((0.0, 0.0), (0.0, -2.0))  # d0 = 2
    w.go((0.0, -0.75))
    m = w.go((0.0, -1.5), stop=True)  # d_T = 0.5, p = 1.5 < d0
    assert m["success"] == 0.0 and m["spl"] == 0.0
    assert m["soft_spl"] == pytest.approx((1 - 0.5 / 2.0) * 2.0 / 2.0)
    assert m["distance_to_goal"] == pytest.approx(0.5)
    w2 = Walker((0.0, 0.0), (0.0, -2.0))
    m2 = w2.go((0.0, -1.905), stop=True)  # d_T = 0.095 < 0.1: success
    assert m2["success"] == 1.0 and m2["spl"] == pytest.approx(1.0)


def test_never_stopping_is_no_success_even_at_the_goal():
    w = Walker((0.0, 0.0), (0.0, -1.0))
    for k in range(1, 5):
        w.go((0.0, -0.25 * k))
    for _ in range(495):  # turning in place at the goal until the step limit
        m = w.go((0.0, -1.0))
    assert m["num_steps"] == 499 and m["distance_to_goal"] == 0.0
    assert m["success"] == 0.0 and m["spl"] == 0.0
    assert m["soft_spl"] == pytest.approx(1.0)  # soft success needs no STOP


def _corridor():
    occ = np.ones((40, 200), bool)
    occ[2:-2, 2:-2] = False  # a 10 m x 2 m room, walls 0.1 m
    return Scene("c", "test", (0.0, 0.0), occ, np.zeros((0, 4)), [], np.zeros((0, 2)), [], [])


def test_episode_sim_straight_run_in_a_room():
    s = _corridor()
    grid = NavGrid(s)
    dist, _ = grid.distance_field(np.array([s.world_to_cell(8.525, 1.025)]))
    field = type("F", (), {"distance": dist})()
    yaw = -math.pi / 2  # heading +x
    ep = Episode("e0", "c.npz", [1.025, 0.0, 1.025], yaw_to_quaternion(yaw), "chair")
    sim = EpisodeSim(s, field, ep)
    d0 = sim.metrics["distance_to_goal"]
    assert d0 == pytest.approx(7.5, abs=1e-4)
    for _ in range(30):
        sim.step(MOVE_FORWARD)
    sim.step(TURN_LEFT)
    sim.step(STOP)
    m = sim.metrics
    assert sim.done and m["num_steps"] == 32 and m["collisions"] == 0
    assert m["success"] == 1.0 and m["spl"] == pytest.approx(1.0, abs=1e-4)
    with pytest.raises(EdgeNavError, match="e0"):
        sim.step(MOVE_FORWARD)
    sim.reset()
    for _ in range(40):  # runs into the far wall: collisions, no further displacement
        sim.step(MOVE_FORWARD)
    assert sim.metrics["collisions"] > 0 and sim.position[0] < 9.7 and not sim.done
    with pytest.raises(EdgeNavError, match="unknown action"):
        sim.step(7)
