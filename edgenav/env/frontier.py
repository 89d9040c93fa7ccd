"""An expert the student can follow: explore the agent's own map's frontier, then the shortest
path to the goal once the goal has been seen.

The greedy geodesic expert knows where the goal is before the agent can see it, so a student
imitating its first steps learns to guess (the imitation gap; Habitat-Web, Ramrakhya et al.
2022). This expert uses only what the agent has seen while it searches:

- Explore: plan on the agent's ``EgoMap`` (built from the same depth, rgb, gps and compass the
  student gets), over explored free cells kept one cell (0.2 m) off obstacles, to the frontier
  (explored free cells next to unexplored ones) that is cheapest as path length plus
  ``TURN_COST_M`` per radian of turning toward it. Re-planned every step, so the label is a
  function of the map and pose the student also sees, not of a hidden plan or of walls it has
  not seen; the turning cost keeps it from dithering between two equally near frontiers.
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
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from edgenav.env.egomap import EgoMap
from edgenav.env.expert import GreedyGeodesicFollower
from edgenav.env.geodesic import GoalField, NavGrid, distance_at
from edgenav.env.scene import TURN_LEFT, heading

SEEN_PIXELS = 60  # of 160 x 120: ~4 x 4 pixels after the LAM's resize to 64 x 64
SEEN_MAX_DEPTH = 0.999  # normalised depth: nearer than the 5 m clip
INNER_M = 0.7  # goal view points this close to the object's box (success allows 1.0 m)
NEAR_FRONTIER_M = 0.6  # frontier cells this close are being explored by looking, not walking
TURN_COST_M = 0.5  # metres of path a radian of turning is worth when choosing a frontier
NEAR_WALL_COST = 3.0  # path cost multiplier on cells next to an obstacle (keeps 0.2 m clear)
BUMP_PENALTY = 1.0  # a colliding primitive loses to any that moves (habitat-sim's is 0.25)
BUMP_AHEAD_M = 0.3  # a collision blocks the map cell this far ahead for the expert's plans
MIN_FRONTIER_CELLS = 3  # smaller frontier specks are sampling gaps, not openings


class MapPlanner:
    """Shortest paths on one scale of an ``EgoMap`` (episode frame, 8-connected cells)."""

    def __init__(self, egomap: EgoMap, layer: int = 0, bumps=()):
        self.layer = egomap.layers[layer]
        rows, cols = self.layer.window(margin=2)
        self.rows, self.cols = rows, cols
        known = self.layer.explored[rows, cols]
        obstacle = self.layer.obstacle[rows, cols].copy()
        for fwd, right in bumps:
            r, c = self.cell_of(fwd, right)
            if 0 <= r < obstacle.shape[0] and 0 <= c < obstacle.shape[1]:
                obstacle[r, c] = True
        self.known, self.obstacle = known, obstacle
        k = int(round(NEAR_FRONTIER_M / self.layer.cell_m))
        yy, xx = np.mgrid[-k : k + 1, -k : k + 1]
        # Frontier cells near the trail were looked at from up close (or lie where the camera
        # cannot see, e.g. inside furniture): they are not worth walking to again.
        self.looked = ndimage.binary_dilation(self.layer.visited[rows, cols],
                                              structure=yy**2 + xx**2 <= k * k)  # fmt: skip
        self.free = known & ~obstacle
        # Cells touching an obstacle cost NEAR_WALL_COST x to cross: paths keep the agent's
        # radius off walls where they can, yet every explored free cell has a finite distance
        # (a field with holes next to walls strands the greedy follower).
        near = ndimage.binary_dilation(obstacle, structure=np.ones((3, 3), bool))
        self.cost = np.where(near, NEAR_WALL_COST, 1.0)
        self.cell = self.layer.cell_m

    def cell_of(self, fwd: float, right: float) -> tuple[int, int]:
        lay = self.layer
        r = int(math.floor(fwd / lay.cell_m)) + lay.half - self.rows.start
        c = int(math.floor(right / lay.cell_m)) + lay.half - self.cols.start
        return r, c

    def frame_point(self, r: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cell centres -> episode frame (forward, right)."""
        lay = self.layer
        return ((r + self.rows.start - lay.half + 0.5) * lay.cell_m,
                (c + self.cols.start - lay.half + 0.5) * lay.cell_m)  # fmt: skip

    def graph(self, free: np.ndarray):
        """8-connected graph of ``free`` cells (a diagonal needs both side cells free, so no
        corner is cut) and the cell -> node index (-1: not a node)."""
        h, w = free.shape
        index = np.full(free.shape, -1, np.int64)
        index[free] = np.arange(int(free.sum()))
        pad, ipad = np.pad(free, 1), np.pad(index, 1, constant_values=-1)

        def shifted(a, dr, dc):
            return a[1 + dr : 1 + dr + h, 1 + dc : 1 + dc + w]

        cpad = np.pad(self.cost, 1)
        src, dst, wts = [], [], []
        for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
            ok = free & shifted(pad, dr, dc)
            if dr and dc:
                ok &= shifted(pad, dr, 0) & shifted(pad, 0, dc)
            src.append(index[ok])
            dst.append(shifted(ipad, dr, dc)[ok])
            mean_cost = 0.5 * (self.cost[ok] + shifted(cpad, dr, dc)[ok])
            wts.append(math.hypot(dr, dc) * self.cell * mean_cost)
        s, d, ww = np.concatenate(src), np.concatenate(dst), np.concatenate(wts)
        n = int(free.sum())
        g = coo_matrix((np.concatenate([ww, ww]), (np.concatenate([s, d]), np.concatenate([d, s]))),
                       shape=(n, n))  # fmt: skip
        return g.tocsr(), index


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
        self._bumps: list[tuple[float, float]] = []  # episode-frame points it bumped into

    def next_action(self, sim, egomap: EgoMap) -> int:
        x, z, yaw = *sim.position, sim.yaw
        if sim.collided:  # what blocked the step is under the camera's minimum depth: note it
            fwd, right, theta = egomap.pose
            self._bumps.append((fwd + BUMP_AHEAD_M * math.cos(theta),
                                right - BUMP_AHEAD_M * math.sin(theta)))  # fmt: skip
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
        """A world (x, z) -> metres-to-target lookup on the map, False when every frontier is
        near (turn and look), None when nothing is left to explore or reachable.

        Path costs are clearance-weighted (``MapPlanner``), so distances are what the follower
        compares, in metres with a toll near walls."""
        plan = MapPlanner(egomap, bumps=self._bumps)
        fwd, right, theta = egomap.pose
        ar, ac = plan.cell_of(fwd, right)
        if not (0 <= ar < plan.free.shape[0] and 0 <= ac < plan.free.shape[1]):
            return None
        free = plan.free.copy()
        free[ar, ac] = True  # the agent stands on free space even when next to a wall
        return self._plan_on(plan, free, sim, (ar, ac), (fwd, right, theta))

    def _plan_on(self, plan, free, sim, agent_cell, pose):
        fwd, right, theta = pose
        front = self._frontier(plan, free)
        if not front.any():
            return None
        graph, index = plan.graph(free)
        d_agent = dijkstra(graph, indices=int(index[agent_cell]))
        fr, fc = np.nonzero(front)
        d = d_agent[index[fr, fc]]
        pf, pr = plan.frame_point(fr, fc)
        near = np.hypot(pf - fwd, pr - right) <= NEAR_FRONTIER_M
        ok = np.isfinite(d) & ~near & ~plan.looked[fr, fc]
        if not ok.any():
            return False if (np.isfinite(d) & near).any() else None
        bearing = np.arctan2(-(pr - right), pf - fwd)  # left of forward is positive, as yaw
        turn = np.abs((bearing - theta + math.pi) % (2 * math.pi) - math.pi)
        best = int(np.argmin(np.where(ok, d + TURN_COST_M * turn, np.inf)))
        labels = ndimage.label(front, structure=np.ones((3, 3), bool))[0]
        cr, cc = np.nonzero(labels == labels[fr[best], fc[best]])
        field = np.full(free.shape, np.inf, np.float32)
        field[free] = dijkstra(graph, indices=np.unique(index[cr, cc]), min_only=True)
        lattice = _FrameLattice(plan)
        to_frame = _world_to_frame(sim)
        return lambda x, z: distance_at(field, lattice, *to_frame(x, z))

    @staticmethod
    def _frontier(plan: MapPlanner, free: np.ndarray) -> np.ndarray:
        cross = ndimage.generate_binary_structure(2, 1)  # 4-neighbours: no diagonal leaks
        unknown_near = ndimage.binary_dilation(~plan.known, structure=cross)
        front = free & unknown_near
        labels, n = ndimage.label(front, structure=np.ones((3, 3), bool))
        if n == 0:
            return front
        sizes = np.bincount(labels.ravel())
        return (sizes >= MIN_FRONTIER_CELLS)[labels] & front


class _FrameLattice:
    """``distance_at``'s view of a planner window: x = metres right, z = metres forward."""

    def __init__(self, plan: MapPlanner):
        lay = plan.layer
        self.cell_m = lay.cell_m
        self.origin_xz = ((plan.cols.start - lay.half) * lay.cell_m,
                          (plan.rows.start - lay.half) * lay.cell_m)  # fmt: skip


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
