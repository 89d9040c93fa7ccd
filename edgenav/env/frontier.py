"""An expert the student can follow: explore the agent's own frontier, then the shortest path.

The greedy geodesic expert knows where the goal is before the agent can see it, so a student
imitating its first steps learns to guess (the imitation gap; Habitat-Web, Ramrakhya et al.
2022). This expert sees only what the agent has seen:

- Explore: while no instance of the goal category has been seen, walk to the nearest frontier
  (explored-free cells next to unexplored ones) of the agent's own ``EgoMap`` - built from the
  same depth, rgb, gps and compass the student gets - re-planned every step, so the label is a
  function of the map and pose the student also sees, not of a hidden plan.
- Approach: once a goal instance has been seen (at least ``SEEN_PIXELS`` of it in the semantic
  frame, nearer than the depth cut-off: big enough for the student to see in its 64 x 64 frame),
  take the geodesic shortest path to that instance's view points and STOP inside.

Paths are planned on the true navigable grid (the expert may know walls; the student learns
obstacle avoidance from depth): the frontier field on a 2x coarser lattice (10 cm, ~4x fewer
nodes, so a field per step costs a few ms), the goal field on the scene's own 5 cm grid. The
goal field is seeded at the view points within ``INNER_M`` of the object's box, so the STOP
comes a little inside the 1 m success region, with a margin for the student's stopping noise.
With nothing left to explore and no goal seen (rare), it falls back to the greedy geodesic
expert on the episode's own goal field, and counts that in ``fallbacks``.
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
NEAR_FRONTIER_M = 0.5  # frontier cells this close are being explored by looking, not walking
KEEP_FRACTION = 0.5  # a committed frontier cluster is kept while half its cells are frontier
SEARCH_START_M, SEARCH_MAX_M = 3.0, 100.0  # nearest-frontier search radii (doubling)
FIELD_MARGIN_M = 1.0  # the plan's field reaches this far past the agent (a detour's worth)


class FrontierExpert:
    """The explore-then-approach expert for one episode of an ``ObjectNavEnv``-like state.

    ``look(semantic, depth)`` after every observation notes the goal instances in view;
    ``next_action(sim, egomap)`` reads the running ``EpisodeSim`` (pose) and the agent's map.
    """

    def __init__(self, grid: NavGrid, goal_field: GoalField):
        self.grid, self.goal_field, self.coarse = grid, goal_field, grid.coarse
        scene = grid.scene
        self.scene = scene
        self.goal_ids = np.array(sorted(goal_field.view_points), np.int64)
        self.follower = GreedyGeodesicFollower(scene, np.zeros(scene.shape, np.float32))
        self.reset()

    def reset(self) -> None:
        self.seen: set[int] = set()
        self.fallbacks = 0
        self.mode = "explore"
        self.follower.reset()
        self._approach: np.ndarray | None = None
        self._plan: tuple[np.ndarray, list] | None = None  # (field, target coarse cells)

    def next_action(self, sim, egomap: EgoMap) -> int:
        x, z = sim.position
        if self._approach is not None:
            self.mode = "approach"
            return self._follow(self._approach, self.scene, x, z, sim.yaw, stop=True)
        field = self._frontier_field(sim, egomap)
        if field is None:
            self.mode = "fallback"
            self.fallbacks += 1
            return self._follow(self.goal_field.distance, self.scene, x, z, sim.yaw, stop=True)
        self.mode = "explore"
        if not math.isfinite(distance_at(field, self.coarse.lattice, x, z)):
            return TURN_LEFT  # every frontier is within NEAR_FRONTIER_M: look around
        return self._follow(field, self.coarse.lattice, x, z, sim.yaw, stop=False)

    def _follow(self, distance, lattice, x, z, yaw, stop: bool) -> int:
        f = self.follower
        f.distance, f.lattice = distance, lattice
        return f.next_action(x, z, yaw) if stop else f.move_action(x, z, yaw)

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

    def _frontier_field(self, sim, egomap: EgoMap) -> np.ndarray | None:
        """Coarse geodesic field to the committed frontier cluster; a new cluster (the one
        holding the geodesically nearest frontier cell) is chosen when the agent has reached
        the committed one or looking has explored most of it. None: nothing left to explore.

        Commitment matters: re-planning to the nearest frontier every step flips between two
        frontiers as turning reveals one or the other (a 180 degree dither)."""
        points, labels = egomap.frontier()
        if len(points) == 0:
            return None
        x, z = self._to_world(sim, points[:, 0], points[:, 1])
        ax, az = sim.position
        cells, ok = self.coarse.snap(x, z)
        ok &= np.hypot(x - ax, z - az) > NEAR_FRONTIER_M
        cells, labels = cells[ok], labels[ok]
        if self._plan is not None and self._plan_valid(cells, ax, az):
            return self._plan[0]
        if len(cells) == 0:
            return np.full(self.coarse.navigable.shape, np.inf, np.float32)
        return self._new_plan(cells, labels, ax, az)

    def _plan_valid(self, cells: np.ndarray, ax: float, az: float) -> bool:
        field, target = self._plan
        if distance_at(field, self.coarse.lattice, ax, az) < NEAR_FRONTIER_M:
            return False  # arrived
        still = {tuple(c) for c in cells}
        return sum(tuple(c) in still for c in target) >= KEEP_FRACTION * len(target)

    def _new_plan(self, cells: np.ndarray, labels: np.ndarray, ax: float, az: float):
        """Search outward from the agent (doubling radius) for the nearest frontier cell, then
        a field from its cluster out to a little beyond the agent."""
        here, _ = self.coarse.snap(np.array([ax]), np.array([az]))
        limit = SEARCH_START_M
        while True:
            d = self.coarse.field(here, limit)[cells[:, 0], cells[:, 1]]
            if np.isfinite(d).any() or limit > SEARCH_MAX_M:
                break
            limit *= 2
        if not np.isfinite(d).any():
            self._plan = None
            return None
        nearest = int(np.argmin(d))
        target = np.unique(cells[labels == labels[nearest]], axis=0)
        field = self.coarse.field(target, float(d[nearest]) + FIELD_MARGIN_M)
        self._plan = (field, [tuple(c) for c in target])
        return field

    @staticmethod
    def _to_world(sim, fwd: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Episode frame (metres forward, right of the start pose) -> world (x, z)."""
        x0, _, z0 = sim.episode.start_position
        yaw0 = sim.episode.start_yaw
        fx, fz = heading(yaw0)
        rx, rz = math.cos(yaw0), -math.sin(yaw0)
        return x0 + fwd * fx + right * rx, z0 + fwd * fz + right * rz
