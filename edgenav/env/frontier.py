"""An expert the student can follow: explore the agent's own map's frontier, then the shortest
path to the goal once the goal has been seen.

The greedy geodesic expert knows where the goal is before the agent can see it, so a student
imitating its first steps learns to guess (the imitation gap; Habitat-Web, Ramrakhya et al.
2022). This expert uses only what the agent has seen while it searches:

- Explore: follow the frontier plan of the agent's ``EgoMap`` (explore.py: built from the same
  depth, rgb, gps and compass the student gets, re-planned every step, shown to the student as
  the map's plan channel), so the label is a function of what the student sees, not of a hidden
  plan or of walls it has not seen.
- Approach: once a goal instance has been seen (at least ``SEEN_PIXELS`` of it in the semantic
  frame, nearer than the depth cut-off: big enough for the student to see in its 64 x 64 frame),
  take the geodesic shortest path to that instance's view points and STOP inside. The goal
  field is seeded at the view points within ``INNER_M`` of the object's box, so the STOP comes a
  little inside the 1 m success region, with a margin for the student's stopping noise.

Motion primitives are scored by habitat-sim's greedy rule (expert.py) with the true motion (the
expert knows what a step would hit). With nothing left to explore and no goal seen (rare), it
falls back to the greedy geodesic expert on the episode's goal field and counts that.
"""

from __future__ import annotations

import math
from functools import cached_property

import numpy as np

from edgenav.env.egomap import EgoMap
from edgenav.env.expert import GreedyGeodesicFollower
from edgenav.env.geodesic import GoalField, NavGrid, distance_at
from edgenav.env.scene import TURN_LEFT, heading

SEEN_PIXELS = 60  # of 160 x 120: ~4 x 4 pixels after the LAM's resize to 64 x 64
SEEN_MAX_DEPTH = 0.999  # normalised depth: nearer than the 5 m clip
INNER_M = 0.7  # goal view points this close to the object's box (success allows 1.0 m)
BUMP_PENALTY = 1.0  # a colliding primitive loses to any that moves (habitat-sim's is 0.25)


class FrontierExpert:
    """The explore-then-approach expert for one episode of an ``ObjectNavEnv``-like state.

    ``look(semantic, depth)`` after every observation notes the goal instances in view;
    ``next_action(sim, egomap)`` reads the running ``EpisodeSim`` (pose) and the agent's map.
    """

    def __init__(self, grid: NavGrid, goal_field: GoalField):
        self.grid, self.goal_field, self.scene = grid, goal_field, grid.scene
        self.goal_ids = np.array(sorted(goal_field.view_points), np.int64)
        self.follower = GreedyGeodesicFollower(
            self.scene, goal_field.distance, collision_penalty=BUMP_PENALTY
        )
        self.reset()

    def reset(self) -> None:
        self.seen: set[int] = set()
        self.fallbacks = 0
        self.mode = "explore"
        self.follower.reset()
        self._approach: np.ndarray | None = None

    def next_action(self, sim, egomap: EgoMap) -> int:
        x, z, yaw = *sim.position, sim.yaw
        f = self.follower
        if self._approach is not None:
            self.mode = "approach"
            f.distance, f.lookup = self._approach, None
            return f.next_action(x, z, yaw)
        lookup = self._explore_lookup(sim, egomap)
        if lookup is None:
            self.mode = "fallback"
            self.fallbacks += 1
            f.distance, f.lookup = self.goal_field.distance, None
            return f.next_action(x, z, yaw)
        self.mode = "explore"
        if lookup is False:
            return TURN_LEFT  # every frontier is within NEAR_FRONTIER_M: look around
        f.lookup = lookup
        return f.move_action(x, z, yaw)

    def look(self, semantic: np.ndarray, depth: np.ndarray) -> None:
        """Add goal instances seen in this frame; (re)build the approach field if any is new."""
        if len(self.goal_ids) == 0:
            return
        ids = semantic[..., 0][depth[..., 0] < SEEN_MAX_DEPTH]
        counts = np.bincount(ids.ravel(), minlength=int(self.goal_ids.max()) + 1)
        new = {int(i) for i in self.goal_ids if counts[i] >= SEEN_PIXELS} - self.seen
        if not new:
            return
        self.seen |= new
        cells = np.concatenate([self._inner[i] for i in sorted(self.seen)])
        dist, _ = self.grid.distance_field(cells)
        self._approach = dist if np.isfinite(dist).any() else None

    @cached_property
    def _inner(self) -> dict[int, np.ndarray]:
        out = {}
        for inst_id, cells in self.goal_field.view_points.items():
            x0, z0, x1, z1 = self.scene.instance(inst_id).bbox_xz
            x, z = self.scene.cell_to_world(cells[:, 0], cells[:, 1])
            gap = np.hypot(np.maximum(0, np.maximum(x0 - x, x - x1)),
                           np.maximum(0, np.maximum(z0 - z, z - z1)))  # fmt: skip
            inner = cells[gap <= INNER_M]
            out[inst_id] = inner if len(inner) else cells
        return out

    def _explore_lookup(self, sim, egomap: EgoMap):
        """The map's explore plan as a world (x, z) -> metres lookup; False when the plan says
        look around, None when nothing is left to explore."""
        plan = egomap.plan
        if plan is None:
            return None
        if plan.look:
            return False
        lattice = _FrameLattice(egomap.layers[0], plan)
        to_frame = _world_to_frame(sim)
        return lambda x, z: distance_at(plan.field, lattice, *to_frame(x, z))


class _FrameLattice:
    """``distance_at``'s view of a plan window: x = metres right, z = metres forward."""

    def __init__(self, layer, plan):
        self.cell_m = layer.cell_m
        self.origin_xz = ((plan.c0 - layer.half) * layer.cell_m,
                          (plan.r0 - layer.half) * layer.cell_m)  # fmt: skip


def _world_to_frame(sim):
    """World (x, z) -> (metres right, metres forward) of the episode's start pose."""
    x0, _, z0 = sim.episode.start_position
    yaw0 = sim.episode.start_yaw
    fx, fz = heading(yaw0)
    rx, rz = math.cos(yaw0), -math.sin(yaw0)

    def convert(x: float, z: float) -> tuple[float, float]:
        dx, dz = x - x0, z - z0
        return dx * rx + dz * rz, dx * fx + dz * fz

    return convert
