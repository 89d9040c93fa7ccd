"""Geodesic distances on the 5 cm navigable grid, without a navmesh.

Habitat measures string-pulled paths on a Recast navmesh. Here the navigable cells (see
``scene.navigable_from_occupancy``) form a lattice graph whose moves reach up to 3 cells
(32-connected: king, knight and (1, 3)/(2, 3) moves), a move allowed only when every cell its
straight line passes is navigable. In open space a path on this lattice is at most
1/cos(9.2 deg) - 1 = 1.3 % longer than the straight line (16-connected: 2.75 %, which bends
around wall ends pushed to about 3 %), so the issue's 3 % holds with margin.
``scipy.sparse.csgraph.dijkstra`` with all view-point cells as sources (``min_only=True``)
gives one multi-goal field per (scene, category) in one call.

A lookup at an arbitrary point (the agent is not at cell centres after a 0.25 m step) takes
the minimum over the 3x3 neighbouring cells of field + straight distance to the cell centre,
an any-angle last step that keeps the error second order in the offset, so the expert's score
differences between primitives (a few cm) are not swamped by cell snapping.

View points follow Habitat's ObjectNav: navigable points on a 0.1 m grid (every other cell)
within 1.0 m of the object's bounding box from which the object is visible, with line of sight
tested on a grid of what blocks the camera height band (walls, tall furniture).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property, lru_cache

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import dijkstra

from edgenav.env.scene import CAMERA_HEIGHT_M, Instance, Scene

VIEW_POINT_RADIUS_M = 1.0  # "within 1.0 m of the object"
VIEW_POINT_STRIDE = 2  # cells: view points on a 0.1 m grid
SIGHT_STEP_CELLS = 0.5  # line-of-sight samples per cell along a ray

NEIGHBOUR_RADIUS = 3  # moves up to 3 cells away: 32-connected (2 would be 16-connected)


@lru_cache
def moves(radius: int = NEIGHBOUR_RADIUS) -> dict[tuple[int, int], tuple[tuple[int, int], ...]]:
    """Undirected lattice moves (dr, dc) with max(|dr|, |dc|) <= radius and gcd 1, each with
    the cells its straight line passes through (all must be navigable; a line through a cell
    corner needs both cells beside it, so diagonals cannot cut corners)."""
    out = {}
    for dr in range(0, radius + 1):
        for dc in range(-radius, radius + 1):
            if (dr == 0 and dc <= 0) or math.gcd(dr, abs(dc)) != 1:
                continue
            t = np.linspace(0.0, 1.0, 2001)[:, None]
            normal = np.array([-dc, dr]) / math.hypot(dr, dc) * 1e-4
            cells = set()
            for off in (-normal, normal):
                pts = np.floor(0.5 + t * np.array([dr, dc]) + off).astype(int)
                cells |= {(int(a), int(b)) for a, b in pts}
            cells -= {(0, 0), (dr, dc)}
            out[(dr, dc)] = tuple(sorted(cells))
    return out


def grid_graph(
    navigable: np.ndarray, cell_m: float, radius: int = NEIGHBOUR_RADIUS
) -> tuple[csr_matrix, np.ndarray]:
    """Undirected lattice graph of navigable cells: (csr matrix, node index, -1 = none)."""
    rows, cols = navigable.shape
    index = np.full(navigable.shape, -1, dtype=np.int64)
    index[navigable] = np.arange(int(navigable.sum()))
    pad = radius
    nav = np.pad(navigable, pad, constant_values=False)

    def shifted(dr: int, dc: int) -> np.ndarray:
        return nav[pad + dr : pad + dr + rows, pad + dc : pad + dc + cols]

    src, dst, wts = [], [], []
    for (dr, dc), passed in moves(radius).items():
        ok = navigable & shifted(dr, dc)
        for pr, pc in passed:
            ok &= shifted(pr, pc)
        r, c = np.nonzero(ok)
        src.append(index[r, c])
        dst.append(index[r + dr, c + dc])
        wts.append(np.full(len(r), math.hypot(dr, dc) * cell_m))
    n = int(navigable.sum())
    graph = coo_matrix(
        (np.concatenate(wts), (np.concatenate(src), np.concatenate(dst))), shape=(n, n)
    ).tocsr()
    return graph, index


@dataclass
class GoalField:
    """Multi-source geodesic field of one goal category: metres to the nearest view point."""

    category: int
    distance: np.ndarray  # float32 [rows, cols], inf where unreachable or not navigable
    nearest: np.ndarray  # int32 [rows, cols]: instance id of the nearest goal, -1 if none
    view_points: dict[int, np.ndarray]  # instance id -> int [K, 2] (row, col) cells


@dataclass
class NavGrid:
    """Per-scene geodesic machinery: graph, line-of-sight grid, view points, goal fields."""

    scene: Scene
    _fields: dict[int, GoalField] = field(default_factory=dict, repr=False)

    @cached_property
    def _graph(self) -> tuple[csr_matrix, np.ndarray]:
        return grid_graph(self.scene.navigable, self.scene.cell_m)

    @cached_property
    def sight(self) -> np.ndarray:
        """Cells blocked at the camera height (what a line of sight cannot pass)."""
        grid = np.zeros(self.scene.shape, dtype=bool)
        for inst in self.scene.instances:
            if inst.y_range[0] <= CAMERA_HEIGHT_M < inst.y_range[1]:
                grid[self.scene.cell_slice(inst.bbox_xz)] = True
        return grid

    # ---- distance fields -------------------------------------------------------------------
    def distance_field(self, sources: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(metres to the nearest source cell, index of that source, -1 if unreachable).

        ``sources``: int [K, 2] (row, col) cells; non-navigable ones are ignored.
        """
        graph, index = self._graph
        shape = self.scene.shape
        dist = np.full(shape, np.inf, dtype=np.float32)
        which = np.full(shape, -1, dtype=np.int64)
        sources = np.asarray(sources, dtype=np.int64).reshape(-1, 2)
        nodes = index[sources[:, 0], sources[:, 1]] if len(sources) else np.zeros(0, np.int64)
        keep = nodes >= 0
        if not keep.any():
            return dist, which
        node_to_source = np.full(graph.shape[0], -1, dtype=np.int64)
        node_to_source[nodes[keep][::-1]] = np.flatnonzero(keep)[::-1]
        d, _, origin = dijkstra(
            graph,
            directed=False,
            indices=np.unique(nodes[keep]),
            min_only=True,
            return_predecessors=True,
        )
        nav = index >= 0
        dist[nav] = d
        reached = origin >= 0
        src = np.full(len(origin), -1, dtype=np.int64)
        src[reached] = node_to_source[origin[reached]]
        which[nav] = src
        return dist, which

    def goal_field(
        self, category: int, view_points: dict[int, np.ndarray] | None = None
    ) -> GoalField:
        """The field of one category (cached). View points default to ``self.view_points``."""
        if view_points is None and category in self._fields:
            return self._fields[category]
        if view_points is None:
            view_points = {
                inst.id: self.view_points(inst) for inst in self.scene.goal_instances(category)
            }
        ids = [i for i, vp in view_points.items() for _ in range(len(vp))]
        cells = np.concatenate([*view_points.values(), np.zeros((0, 2), np.int64)]).astype(np.int64)
        dist, which = self.distance_field(cells)
        nearest = np.where(which >= 0, np.asarray(ids + [-1], np.int32)[which], -1).astype(np.int32)
        gf = GoalField(category, dist, nearest, view_points)
        self._fields[category] = gf
        return gf

    def point_distance(self, a_xz, b_xz) -> float:
        """Geodesic distance between two world points (nearest cells), inf if unreachable."""
        dist, _ = self.distance_field(np.array([self.scene.world_to_cell(*b_xz)]))
        return distance_at(dist, self.scene, *a_xz)

    # ---- view points -----------------------------------------------------------------------
    def view_points(self, inst: Instance) -> np.ndarray:
        """int [K, 2] cells: navigable, on the 0.1 m grid, within 1 m of the box, seeing it."""
        scene = self.scene
        x0, z0, x1, z1 = inst.bbox_xz
        r = VIEW_POINT_RADIUS_M
        rs, cs = scene.cell_slice((x0 - r, z0 - r, x1 + r, z1 + r))
        rows = np.arange(rs.start, rs.stop)
        cols = np.arange(cs.start, cs.stop)
        rows, cols = rows[rows % VIEW_POINT_STRIDE == 0], cols[cols % VIEW_POINT_STRIDE == 0]
        rr, cc = np.meshgrid(rows, cols, indexing="ij")
        rr, cc = rr.ravel(), cc.ravel()
        x, z = scene.cell_to_world(rr, cc)
        gap = np.hypot(
            np.maximum(0, np.maximum(x0 - x, x - x1)), np.maximum(0, np.maximum(z0 - z, z - z1))
        )
        keep = scene.navigable[rr, cc] & (gap <= r)
        rr, cc = rr[keep], cc[keep]
        if len(rr) == 0:
            return np.zeros((0, 2), np.int64)
        visible = self._visible(inst, rr, cc)
        return np.stack([rr[visible], cc[visible]], axis=1).astype(np.int64)

    def _visible(self, inst: Instance, rr: np.ndarray, cc: np.ndarray) -> np.ndarray:
        """Line of sight from each cell to any of 3x3 points inside the object's footprint."""
        scene = self.scene
        own = np.zeros(scene.shape, dtype=bool)
        own[scene.cell_slice(inst.bbox_xz)] = True
        blocked = self.sight & ~own
        x0, z0, x1, z1 = inst.bbox_xz
        fx = np.linspace(x0, x1, 5)[1:4]
        fz = np.linspace(z0, z1, 5)[1:4]
        tx, tz = np.meshgrid(fx, fz)
        ox, oz = scene.origin_xz
        tc = (tx.ravel() - ox) / scene.cell_m  # target (col, row) in cell units
        tr = (tz.ravel() - oz) / scene.cell_m
        sr, sc = rr[:, None] + 0.5, cc[:, None] + 0.5  # ray starts at cell centres
        length = np.hypot(tr[None] - sr, tc[None] - sc)  # [P, T] cells
        n = int(np.ceil(length.max() / SIGHT_STEP_CELLS)) + 1
        t = np.linspace(0.0, 1.0, n)[None, None, :]
        pr = np.floor(sr[..., None] + (tr[None, :, None] - sr[..., None]) * t).astype(np.int64)
        pc = np.floor(sc[..., None] + (tc[None, :, None] - sc[..., None]) * t).astype(np.int64)
        np.clip(pr, 0, scene.shape[0] - 1, out=pr)
        np.clip(pc, 0, scene.shape[1] - 1, out=pc)
        clear = ~blocked[pr, pc].any(axis=2)  # [P, T]
        return clear.any(axis=1)

    # ---- islands ---------------------------------------------------------------------------
    @cached_property
    def island_radius(self) -> np.ndarray:
        """float [n_islands + 1]: radius (m) of each island about its centroid (habitat-sim's
        island radius); index 0 (not navigable) is 0."""
        labels = self.scene.islands
        n = int(labels.max())
        if n == 0:
            return np.zeros(1)
        idx = np.arange(1, n + 1)
        rr, cc = np.nonzero(labels)
        lab = labels[rr, cc]
        cr = ndimage.mean(rr, lab, idx)
        ccn = ndimage.mean(cc, lab, idx)
        d = np.hypot(rr - cr[lab - 1], cc - ccn[lab - 1]) * self.scene.cell_m
        return np.concatenate([[0.0], ndimage.maximum(d, lab, idx)])


def distance_at(dist: np.ndarray, scene: Scene, x: float, z: float) -> float:
    """Field value at a world point: min over the 3x3 cells of field + distance to centre.

    Plain Python over one 3x3 ``tolist()``: a few microseconds, it runs every env step.
    """
    cell = scene.cell_m
    ox, oz = scene.origin_xz
    r = int((z - oz) // cell)
    c = int((x - ox) // cell)
    rows, cols = dist.shape
    if not (1 <= r < rows - 1 and 1 <= c < cols - 1):
        return float(dist[r, c]) if 0 <= r < rows and 0 <= c < cols else math.inf
    best = math.inf
    z_base = oz + (r - 0.5) * cell - z
    x_base = ox + (c - 0.5) * cell - x
    for i, row in enumerate(dist[r - 1 : r + 2, c - 1 : c + 2].tolist()):
        dz = z_base + i * cell
        for j, v in enumerate(row):
            if v < best:
                best = min(best, v + math.hypot(dz, x_base + j * cell))
    return best
