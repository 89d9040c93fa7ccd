"""Geodesic fields vs exact any-angle distances (open rooms, a wall), view points, islands."""

import math

import numpy as np
import pytest
from scipy.sparse.csgraph import dijkstra

from edgenav.env.geodesic import NavGrid, distance_at
from edgenav.env.scene import ERODED_RADIUS_M, Instance, Scene

TOL = 0.03  # the bound on the relative error in open space


def room(width_m, depth_m, blocks=(), instances=()) -> Scene:
    """Border walls (0.1 m) plus extra blocked boxes (x0, z0, x1, z1); origin (0, 0)."""
    rows, cols = round(depth_m / 0.05), round(width_m / 0.05)
    occ = np.zeros((rows, cols), bool)
    occ[:2], occ[-2:], occ[:, :2], occ[:, -2:] = True, True, True, True
    s = Scene("t", "test", (0.0, 0.0), occ, np.zeros((0, 4)), [], np.zeros((0, 2)), [], [])
    for b in blocks:
        occ[s.cell_slice(b)] = True
    return Scene(
        "t", "test", (0.0, 0.0), occ, np.zeros((0, 4)), [], np.zeros((0, 2)), list(instances), []
    )


def rel_errors(field, s, src_xz, min_dist=0.5):
    rr, cc = np.nonzero(s.navigable)
    x, z = s.cell_to_world(rr, cc)
    exact = np.hypot(x - src_xz[0], z - src_xz[1])
    far = exact >= min_dist
    return (field[rr, cc][far] - exact[far]) / exact[far]


@pytest.mark.parametrize("src", [(5.025, 4.025), (0.725, 0.725)])
def test_open_room_field_within_3_percent_of_euclidean(src):
    s = room(10.0, 8.0)
    grid = NavGrid(s)
    field, which = grid.distance_field(np.array([s.world_to_cell(*src)]))
    err = rel_errors(field, s, src)
    assert err.min() >= -1e-6  # a graph path is never shorter than the straight line
    assert err.max() < TOL
    assert err.mean() < 0.02
    assert (which[s.navigable] == 0).all()


def _convex_block_polygon(box, rho, n=32):
    """The box inflated by a disc of radius rho, as a circumscribed convex polygon (CCW)."""
    x0, z0, x1, z1 = box
    big = rho / math.cos(math.pi / n)
    pts = []
    for k in range(n):
        a = 2 * math.pi * k / n + math.pi / n
        cx = x1 if math.cos(a) > 0 else x0
        cz = z1 if math.sin(a) > 0 else z0
        pts.append((cx + big * math.cos(a), cz + big * math.sin(a)))
    return np.array(pts)


def _crosses_interior(a, b, poly, eps=1e-9):
    """Cyrus-Beck: does segment ab pass through the open convex polygon (CCW)?"""
    edge = np.roll(poly, -1, axis=0) - poly
    normal = np.stack([edge[:, 1], -edge[:, 0]], axis=1)  # outward
    num = np.einsum("ij,ij->i", normal, poly - a)
    den = normal @ (b - a)
    flat = np.abs(den) < 1e-15
    if (flat & (num <= eps)).any():
        return False
    t = num[~flat] / den[~flat]
    t0 = max(0.0, t[den[~flat] < 0].max(initial=0.0))
    t1 = min(1.0, t[den[~flat] > 0].min(initial=1.0))
    return t1 - t0 > eps


def visibility_graph_distances(a, targets, poly):
    """Exact shortest paths around one convex obstacle: a visibility graph over its corners."""
    nodes = np.vstack([a[None], targets, poly])
    n = len(nodes)
    w = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1, n):
            if not _crosses_interior(nodes[i], nodes[j], poly):
                w[i, j] = w[j, i] = np.linalg.norm(nodes[i] - nodes[j]) + 1e-12
    return dijkstra(w, indices=0)[1 : 1 + len(targets)]


def test_wall_room_field_within_3_percent_of_visibility_graph():
    wall = (4.95, 0.0, 5.05, 5.0)  # a wall from the top border down to z = 5 m
    s = room(10.0, 8.0, blocks=[wall])
    grid = NavGrid(s)
    src = (2.525, 2.025)
    field, _ = grid.distance_field(np.array([s.world_to_cell(*src)]))
    # The wall joins the border, so the reference obstacle extends far beyond it (no way over).
    poly = _convex_block_polygon((wall[0], -50.0, wall[2], wall[3]), ERODED_RADIUS_M)
    targets = np.array(
        [(7.525, 2.025), (6.025, 1.025), (8.525, 6.525), (5.525, 4.025), (9.025, 0.925)]
    )
    exact = visibility_graph_distances(np.array(src), targets, poly)
    straight = np.hypot(*(targets - np.array(src)).T)
    assert (exact > straight + 0.3).all()  # the wall really is in the way
    got = np.array([field[s.world_to_cell(*t)] for t in targets])
    errs = (got - exact) / exact
    assert max(abs(e) for e in errs) < TOL, errs


def test_unreachable_is_inf_and_lookup_refines_between_cells():
    s = room(8.0, 4.0, blocks=[(3.9, 0.0, 4.1, 4.0)])  # two sealed halves
    grid = NavGrid(s)
    field, which = grid.distance_field(np.array([s.world_to_cell(1.525, 2.025)]))
    assert np.isinf(field[s.world_to_cell(6.0, 2.0)]) and which[s.world_to_cell(6.0, 2.0)] == -1
    assert grid.point_distance((6.0, 2.0), (1.5, 2.0)) == math.inf
    d = distance_at(field, s, 2.537, 2.041)  # not a cell centre
    assert d == pytest.approx(math.dist((2.537, 2.041), (1.525, 2.025)), rel=0.01)
    # Multi-source field is the minimum of the single-source ones.
    a, b = s.world_to_cell(1.0, 1.0), s.world_to_cell(3.0, 3.0)
    both, _ = grid.distance_field(np.array([a, b]))
    fa, _ = grid.distance_field(np.array([a]))
    fb, _ = grid.distance_field(np.array([b]))
    assert np.allclose(both, np.minimum(fa, fb))
    assert grid.island_radius.shape == (3,) and (grid.island_radius[1:] > 1.5).all()


def test_view_points_are_near_visible_and_on_the_grid():
    # A plant in the left half; a wall with a door gap separates the right half.
    plant = Instance(1, "plant", 2, (1.0, 1.0, 1.4, 1.4), (0.0, 1.0), "r", (0, 200, 0))
    wall = Instance(2, "wall", None, (1.95, 0.0, 2.05, 3.0), (0.0, 2.5), "", (200, 200, 200))
    s = room(6.0, 4.0, blocks=[wall.bbox_xz, plant.bbox_xz], instances=[plant, wall])
    grid = NavGrid(s)
    vps = grid.view_points(plant)
    assert len(vps) > 20
    assert (vps % 2 == 0).all() and s.navigable[vps[:, 0], vps[:, 1]].all()
    x, z = s.cell_to_world(vps[:, 0], vps[:, 1])
    gap = np.hypot(
        np.maximum(0, np.maximum(1.0 - x, x - 1.4)), np.maximum(0, np.maximum(1.0 - z, z - 1.4))
    )
    assert (gap <= 1.0 + 1e-9).all()
    assert (x < 1.95).all()  # nothing behind the wall, although within 1 m of the box
    gf = grid.goal_field(2)
    assert gf.distance[vps[:, 0], vps[:, 1]].max() == 0.0
    assert (gf.nearest[np.isfinite(gf.distance)] == 1).all()
    assert np.isfinite(gf.distance[s.world_to_cell(4.0, 3.5)])  # through the gap below the wall
