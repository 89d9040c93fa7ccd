"""Frontier planning on the agent's own map: where to explore next, as a distance field.

A classical planner of map-based ObjectNav agents (SemExp's long-term goal + deterministic local
planner, Chaplot et al. 2020), run on the ``EgoMap``'s fine layer every step:

- walkable cells are explored and not obstacles; a cell touching an obstacle costs
  ``NEAR_WALL_COST`` x to cross, so paths keep the agent's radius off walls where they can but
  every explored free cell has a finite distance;
- frontier cells are walkable cells next to unexplored ones (4-neighbours: walls are drawn as
  4-chains, so no diagonal leaks), in clusters of at least ``MIN_FRONTIER_CELLS``, not within
  ``NEAR_FRONTIER_M`` of the trail (looked at from up close, or where the camera cannot see,
  e.g. inside furniture);
- the target is the frontier cluster whose cell is cheapest as path length from the agent plus
  ``TURN_COST_M`` per radian of turning toward it (the turn cost keeps a re-planning agent from
  dithering between two equally near frontiers);
- the plan is the path-cost field from that cluster, over the walkable cells.

Everything is a function of the map and the pose, i.e. of the agent's own sensors. The plan is
what the map's ``plan`` channel shows the LAM and what the frontier expert follows, so the
expert's exploring labels follow from what the student sees.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

if TYPE_CHECKING:
    from edgenav.env.egomap import EgoMap

NEAR_FRONTIER_M = 0.6  # frontier cells this close to the trail were looked at from up close
TURN_COST_M = 0.5  # metres of path a radian of turning is worth when choosing a frontier
NEAR_WALL_COST = 3.0  # path cost multiplier on cells next to an obstacle (keeps 0.2 m clear)
MIN_FRONTIER_CELLS = 3  # smaller frontier specks are sampling gaps, not openings


@dataclass
class ExplorePlan:
    """Path cost (metres, near-wall tolls included) to the chosen frontier over a window of the
    map's fine layer: ``field[r - r0, c - c0]`` for layer cell (r, c); inf off walkable cells.
    ``look``: every frontier is right here - turn and look instead of walking."""

    field: np.ndarray
    r0: int
    c0: int
    look: bool = False

    def at_cells(self, r: np.ndarray, c: np.ndarray) -> np.ndarray:
        rr, cc = r - self.r0, c - self.c0
        ok = (rr >= 0) & (rr < self.field.shape[0]) & (cc >= 0) & (cc < self.field.shape[1])
        out = np.full(r.shape, np.inf, np.float32)
        out[ok] = self.field[rr[ok], cc[ok]]
        return out


def grid_graph8(free: np.ndarray, cost: np.ndarray, cell_m: float):
    """8-connected graph of ``free`` cells, edge = length x mean cell cost (a diagonal needs both
    side cells free, so no corner is cut); and the cell -> node index (-1: not a node)."""
    h, w = free.shape
    index = np.full(free.shape, -1, np.int64)
    index[free] = np.arange(int(free.sum()))
    pad, ipad, cpad = np.pad(free, 1), np.pad(index, 1, constant_values=-1), np.pad(cost, 1)

    def shifted(a, dr, dc):
        return a[1 + dr : 1 + dr + h, 1 + dc : 1 + dc + w]

    src, dst, wts = [], [], []
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
        ok = free & shifted(pad, dr, dc)
        if dr and dc:
            ok &= shifted(pad, dr, 0) & shifted(pad, 0, dc)
        src.append(index[ok])
        dst.append(shifted(ipad, dr, dc)[ok])
        wts.append(math.hypot(dr, dc) * cell_m * 0.5 * (cost[ok] + shifted(cpad, dr, dc)[ok]))
    s, d, ww = np.concatenate(src), np.concatenate(dst), np.concatenate(wts)
    n = int(free.sum())
    g = coo_matrix((np.concatenate([ww, ww]), (np.concatenate([s, d]), np.concatenate([d, s]))),
                   shape=(n, n))  # fmt: skip
    return g.tocsr(), index


def plan_explore(egomap: EgoMap) -> ExplorePlan | None:
    """The explore plan for the map's current pose; None when nothing is left to explore."""
    lay = egomap.layers[0]
    rows, cols = lay.window(margin=2)
    planes = lay.planes[rows, cols]
    known, obstacle, visited = planes[..., 0] > 0, planes[..., 1] > 0, planes[..., 2] > 0
    fwd, right, theta = egomap.pose
    ar = int(math.floor(fwd / lay.cell_m)) + lay.half - rows.start
    ac = int(math.floor(right / lay.cell_m)) + lay.half - cols.start
    if not (0 <= ar < known.shape[0] and 0 <= ac < known.shape[1]):
        return None
    free = known & ~obstacle
    free[ar, ac] = True  # the agent stands on free space even when it is next to a wall
    near_wall = ndimage.binary_dilation(obstacle, structure=np.ones((3, 3), bool))
    cost = np.where(near_wall, NEAR_WALL_COST, 1.0)
    front, labels = _frontier(free, known)
    if not front.any():
        return None
    graph, index = grid_graph8(free, cost, lay.cell_m)
    d_agent = dijkstra(graph, indices=int(index[ar, ac]))
    fr, fc = np.nonzero(front)
    d = d_agent[index[fr, fc]]
    if not np.isfinite(d).any():
        return None
    looked = _near_trail(visited, lay.cell_m)[fr, fc]
    if not (np.isfinite(d) & ~looked).any():  # only frontiers right beside the trail: look
        return ExplorePlan(np.full(free.shape, np.inf, np.float32), rows.start, cols.start, True)
    centre_f = (fr + rows.start - lay.half + 0.5) * lay.cell_m
    centre_r = (fc + cols.start - lay.half + 0.5) * lay.cell_m
    bearing = np.arctan2(-(centre_r - right), centre_f - fwd)  # left is positive, as yaw
    turn = np.abs((bearing - theta + math.pi) % (2 * math.pi) - math.pi)
    best = int(np.argmin(np.where(~looked, d + TURN_COST_M * turn, np.inf)))
    cr, cc = np.nonzero(labels == labels[fr[best], fc[best]])
    field = np.full(free.shape, np.inf, np.float32)
    field[free] = dijkstra(graph, indices=np.unique(index[cr, cc]), min_only=True)
    return ExplorePlan(field, rows.start, cols.start)


def _near_trail(visited: np.ndarray, cell_m: float) -> np.ndarray:
    k = int(round(NEAR_FRONTIER_M / cell_m))
    yy, xx = np.mgrid[-k : k + 1, -k : k + 1]
    return ndimage.binary_dilation(visited, structure=yy**2 + xx**2 <= k * k)


def _frontier(free: np.ndarray, known: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(frontier mask, cluster labels): specks under MIN_FRONTIER_CELLS dropped."""
    cross = ndimage.generate_binary_structure(2, 1)
    front = free & ndimage.binary_dilation(~known, structure=cross)
    labels, n = ndimage.label(front, structure=np.ones((3, 3), bool))
    if n == 0:
        return front, labels
    return (np.bincount(labels.ravel()) >= MIN_FRONTIER_CELLS)[labels] & front, labels
