"""Top-down map PNG and episode GIF on a hand-built scene."""

import imageio.v2 as imageio
import numpy as np
import pytest

from edgenav.env.render import Geometry, Raycaster
from edgenav.env.scene import Instance, Room, Scene
from edgenav.env.viz import MapCanvas, episode_frames, save_map, save_video
from edgenav.errors import EdgeNavError


def box_room_scene(size=4.0, box=(0.6, -1.6, 1.2, -1.0)):
    """size x size m room centred at the origin, walls one cell thick, one 'bed' box."""
    n = int(round(size / 0.05))
    occ = np.zeros((n, n), bool)
    occ[[0, -1], :] = occ[:, [0, -1]] = True
    h = size / 2
    x0, z0, x1, z1 = box
    r0, r1 = int((z0 + h) / 0.05), int(np.ceil((z1 + h) / 0.05))
    c0, c1 = int((x0 + h) / 0.05), int(np.ceil((x1 + h) / 0.05))
    occ[r0:r1, c0:c1] = True
    walls = [[-h, -h, h, -h], [h, -h, h, h], [h, h, -h, h], [-h, h, -h, -h]]
    boxes = [[x0, z0, x1, z0], [x1, z0, x1, z1], [x1, z1, x0, z1], [x0, z1, x0, z0]]
    instances = [
        Instance(1, "wall", None, (-h, -h, h, h), (0.0, 2.5), "room", (200, 200, 200)),
        Instance(2, "bed", 1, box, (0.0, 0.6), "room", (40, 90, 200)),
    ]
    return Scene(
        scene_id="box",
        family="test",
        origin_xz=(-h, -h),
        occupancy=occ,
        segments=walls + boxes,
        seg_instance=[1] * 4 + [2] * 4,
        seg_y=[[0, 2.5]] * 4 + [[0, 0.6]] * 4,
        instances=instances,
        rooms=[Room("r0", "bedroom", (-h, -h, h, h), [(-h, -h, h, h)])],
    )


def test_map_png_shows_path_and_view_points(tmp_path):
    scene = box_room_scene()
    path = [(-1.0, 1.0, 0.0), (-1.0, 0.5, 0.0), (-0.5, 0.0, -0.5)]
    out = save_map(
        tmp_path / "map.png",
        scene,
        path_xz=[p[:2] for p in path],
        yaw=path[-1][2],
        view_points_xz=[(0.9, -0.7), (0.4, -1.3)],
        goal_ids=[2],
    )
    img = imageio.imread(out)
    assert img.ndim == 3 and img.shape[0] > 100
    blue = (img[..., 2] > 180) & (img[..., 0] < 80)
    assert blue.sum() > 20  # the path is drawn
    canvas = MapCanvas(scene)
    r, c = canvas.to_px(np.array([[-1.0, 0.75]]))[0]
    assert canvas.stamp([(-1.0, 1.0), (-1.0, 0.5)])[r, c].tolist() != canvas.image[r, c].tolist()


def test_episode_gif_has_one_frame_per_step(tmp_path):
    scene = box_room_scene()
    cast = Raycaster(Geometry.from_scene(scene))
    poses = [(-1.0, 1.0 - 0.25 * t, 0.0) for t in range(4)]
    rgbs = [cast.render(*p)["rgb"] for p in poses]
    frames = episode_frames(MapCanvas(scene), poses, rgbs)
    out = save_video(tmp_path / "ep.gif", frames)
    back = imageio.mimread(out)
    assert len(back) == 4 and back[0].shape[1] > frames[0].shape[0]  # map | camera


def test_bad_video_path_is_an_error(tmp_path):
    with pytest.raises(EdgeNavError, match="gif"):
        save_video(tmp_path / "ep.avi", [np.zeros((4, 4, 3), np.uint8)])
    with pytest.raises(EdgeNavError, match="no frames"):
        save_video(tmp_path / "ep.gif", [])
