"""Raycaster vs analytic geometry on a hand-built box room (no WORLD code needed)."""

import numpy as np
import pytest

from edgenav.env.render import CameraConfig, Geometry, Raycaster
from edgenav.errors import EdgeNavError

H_CEIL, CAM_H = 2.5, 0.88
WALL, BOX = 1, 2
COLOURS = np.array([[0, 0, 0], [200, 200, 200], [30, 160, 60]], np.uint8)


def box_segments(x0, z0, x1, z1):
    return [[x0, z0, x1, z0], [x1, z0, x1, z1], [x1, z1, x0, z1], [x0, z1, x0, z0]]


def room(boxes=()):
    """4 x 4 m room centred at the origin; boxes are (x0, z0, x1, z1, y_lo, y_hi)."""
    segs, ids, bands = box_segments(-2, -2, 2, 2), [WALL] * 4, [[0, H_CEIL]] * 4
    for x0, z0, x1, z1, lo, hi in boxes:
        segs += box_segments(x0, z0, x1, z1)
        ids += [BOX] * 4
        bands += [[lo, hi]] * 4
    return Geometry(segs, ids, bands, COLOURS, ceiling_height=H_CEIL)


def reference(boxes, x, z, yaw, cam):
    """Independent per-pixel 3D ray cast: slab test against boxes, planes for the room."""
    tan_h = np.tan(np.radians(cam.hfov_deg) / 2)
    tan_v = tan_h * cam.height / cam.width
    f = np.array([-np.sin(yaw), -np.cos(yaw)])
    r = np.array([np.cos(yaw), -np.sin(yaw)])
    depth = np.zeros((cam.height, cam.width))
    ids = np.zeros((cam.height, cam.width), int)
    for row in range(cam.height):
        v = tan_v * (1 - (row + 0.5) * 2 / cam.height)
        for col in range(cam.width):
            u = tan_h * ((col + 0.5) * 2 / cam.width - 1)
            d = np.array([*(f + u * r), v])  # (dx, dz, dy) per unit planar depth
            o = np.array([x, z, CAM_H])
            best, best_id = np.inf, 0
            for axis, lim in ((0, 2), (0, -2), (1, 2), (1, -2)):  # walls
                if d[axis] != 0 and (t := (lim - o[axis]) / d[axis]) > 0:
                    best, best_id = min((best, best_id), (t, WALL))
            t = (H_CEIL - CAM_H) / v if v > 0 else CAM_H / -v if v < 0 else np.inf
            if t < best:
                best, best_id = t, 0
            for x0, z0, x1, z1, lo, hi in boxes:
                lo_b, hi_b = np.array([x0, z0, lo]), np.array([x1, z1, hi])
                with np.errstate(divide="ignore", invalid="ignore"):
                    ta, tb = (lo_b - o) / d, (hi_b - o) / d
                t_in = np.nanmax(np.minimum(ta, tb))
                t_out = np.nanmin(np.maximum(ta, tb))
                if 0 < t_in <= t_out and t_in < best:
                    best, best_id = t_in, BOX
            depth[row, col], ids[row, col] = best, best_id
    return depth, ids


def metres(obs, cam):
    return obs["depth"][..., 0] * (cam.max_depth - cam.min_depth) + cam.min_depth


def test_depth_is_planar_distance_to_facing_wall():
    cam = CameraConfig()
    obs = Raycaster(room(), cam).render(0.0, 0.0, 0.0)  # centre, facing -z: wall 2 m ahead
    d = metres(obs, cam)
    tan_v = np.tan(np.radians(39.5)) * 0.75
    v = tan_v * (1 - (np.arange(cam.height) + 0.5) * 2 / cam.height)
    bg = np.where(v > 0, (H_CEIL - CAM_H) / v, CAM_H / -v)
    expected = np.clip(np.minimum(2.0, bg), 0.5, 5.0)
    np.testing.assert_allclose(d, np.broadcast_to(expected[:, None], d.shape), atol=1e-4)
    mid = d[cam.height // 2]
    np.testing.assert_allclose(mid, 2.0, atol=1e-5)  # planar, not ray length, in every column
    assert (obs["semantic"][cam.height // 2] == WALL).all()


@pytest.mark.parametrize(
    "yaw, size", [(0.3, (32, 24)), (np.pi / 4, (32, 24)), (-2.0, (33, 25)), (np.pi, (32, 24))]
)
def test_depth_and_ids_match_3d_reference(yaw, size):
    boxes = [(-0.6, -1.4, 0.2, -0.9, 0.0, 0.45), (0.9, 0.5, 1.5, 1.2, 1.0, 1.6)]
    cam = CameraConfig(width=size[0], height=size[1], max_depth=10.0)
    obs = Raycaster(room(boxes), cam).render(0.1, 0.2, yaw)
    ref_depth, ref_ids = reference(boxes, 0.1, 0.2, yaw, cam)
    sem = obs["semantic"][..., 0]
    assert (sem == ref_ids).mean() > 0.995  # a pixel centre exactly on an edge may differ
    ok = sem == ref_ids
    np.testing.assert_allclose(metres(obs, cam)[ok], np.clip(ref_depth[ok], 0.5, 10.0), atol=2e-3)


def test_low_box_in_front_shows_front_top_and_wall_above():
    box = (-0.25, -1.25, 0.25, -0.75, 0.0, 0.8)
    cam = CameraConfig()
    obs = Raycaster(room([box]), cam).render(0.0, 0.0, 0.0)
    col = obs["semantic"][:, cam.width // 2, 0]
    d = metres(obs, cam)[:, cam.width // 2]
    rows = np.flatnonzero(col == BOX)
    assert rows.size > 10 and (np.diff(rows) == 1).all()  # one solid blob: front + top face
    assert (col[: rows[0]] == WALL).any()  # the wall is seen above the low box
    front = d[rows][np.isclose(d[rows], 0.75, atol=1e-4)]
    assert front.size > 0  # front face at 0.75 m ...
    assert d[rows].max() <= 1.25 + 1e-4 and d[rows].max() > 0.8  # ... and the top face behind it
    assert (obs["semantic"][..., 0] == BOX).sum() > 100


def test_dtypes_shapes_and_shading():
    cam = CameraConfig(width=64, height=48)
    obs = Raycaster(room(), cam).render(0.5, -0.3, 1.0)
    assert obs["rgb"].shape == (48, 64, 3) and obs["rgb"].dtype == np.uint8
    assert obs["depth"].shape == (48, 64, 1) and obs["depth"].dtype == np.float32
    assert obs["semantic"].shape == (48, 64, 1) and obs["semantic"].dtype == np.int32
    assert 0.0 <= obs["depth"].min() and obs["depth"].max() <= 1.0
    far, near = Raycaster(room(), cam).render(0, 1.5, 0), Raycaster(room(), cam).render(0, -1.5, 0)
    row = 24  # mid row hits the wall: a farther wall is darker
    assert far["rgb"][row, 32].sum() < near["rgb"][row, 32].sum()


def test_no_geometry_reads_zero_depth():
    g = Geometry(np.zeros((0, 4)), [], np.zeros((0, 2)), COLOURS, ceiling_height=None)
    cam = CameraConfig(width=16, height=12)
    obs = Raycaster(g, cam).render(0, 0, 0)
    assert (obs["depth"][: cam.height // 2] == 0).all()  # open sky: Habitat reads 0
    assert (obs["depth"][cam.height // 2 :] > 0).all()  # the floor is geometry
    assert (obs["semantic"] == 0).all()


def test_bad_geometry_is_one_line_error():
    with pytest.raises(EdgeNavError, match="instance ids"):
        Geometry([[0, 0, 1, 0]], [7], [[0, 1]], COLOURS)
    with pytest.raises(EdgeNavError, match="segments"):
        Geometry([[0, 0, 1, 0]], [1, 1], [[0, 1]], COLOURS)
