"""Procedural floorplans: reproducible per seed, all six goal categories per family, doors
connecting every room, furniture inside its room."""

import numpy as np
import pytest

from edgenav.env.floorplan import FAMILIES, MAX_POCKET_CELLS, generate_scene
from edgenav.env.geodesic import NavGrid
from edgenav.env.scene import GOAL_CATEGORIES, Scene
from edgenav.errors import EdgeNavError

SEEDS = range(8)


@pytest.fixture(scope="module")
def scenes():
    return {fam: [generate_scene(fam, seed) for seed in SEEDS] for fam in FAMILIES}


def test_same_seed_same_scene_other_seed_other_scene():
    a, b, c = generate_scene("house", 11), generate_scene("house", 11), generate_scene("house", 12)
    assert np.array_equal(a.occupancy, b.occupancy) and np.array_equal(a.segments, b.segments)
    assert a.instances == b.instances and a.rooms == b.rooms
    assert a.occupancy.shape != c.occupancy.shape or not np.array_equal(a.occupancy, c.occupancy)


def test_every_family_covers_the_six_goal_categories_with_view_points(scenes):
    for fam, group in scenes.items():
        seen = set()
        for s in group:
            grid = NavGrid(s)
            seen |= {
                i.goal_category
                for i in s.instances
                if i.goal_category is not None and len(grid.view_points(i))
            }
        assert seen == set(range(len(GOAL_CATEGORIES))), (fam, seen)


def test_doors_connect_every_room(scenes):
    for group in scenes.values():
        for s in group:
            sizes = np.bincount(s.islands.ravel())
            sizes[0] = 0
            main = int(np.argmax(sizes))
            others = np.delete(sizes, [0, main])
            assert others.size == 0 or others.max() <= MAX_POCKET_CELLS  # only tiny pockets
            for room in s.rooms:
                inside = np.zeros(s.shape, bool)
                for rect in room.rects:
                    inside[s.cell_slice(rect)] = True
                on_main = (s.islands == main) & inside
                assert on_main.sum() > 0.5 * (s.navigable & inside).sum(), (s.scene_id, room.name)
            assert len(s.rooms) >= 4


def test_furniture_by_room_type_and_inside_its_room(scenes):
    for group in scenes.values():
        for s in group:
            rooms = {r.name: r for r in s.rooms}
            for inst in s.instances:
                if inst.category in ("wall", "door_frame"):
                    continue
                room = rooms[inst.room]
                cx, _, cz = inst.center
                assert any(x0 <= cx <= x1 and z0 <= cz <= z1 for x0, z0, x1, z1 in room.rects)
                if inst.category == "toilet":
                    assert room.type == "bathroom"
                if inst.category == "bed":
                    assert room.type in ("bedroom", "rest_room")
                if inst.y_range[0] == 0.0:  # floor furniture blocks the agent's height band
                    assert s.occupancy[s.cell_slice(inst.bbox_xz)].all()
            assert len(s.segments) == 4 * len(s.instances)  # every box has its four faces


def test_scene_file_round_trip_and_unknown_family(tmp_path):
    s = generate_scene("cluttered", 3)
    t = Scene.load(s.save(tmp_path / "c.npz"))
    assert np.array_equal(t.navigable, s.navigable) and t.instances == s.instances
    assert t.rooms == s.rooms and t.family == "cluttered" and t.seed == 3
    with pytest.raises(EdgeNavError, match="unknown scene family 'castle'"):
        generate_scene("castle", 0)
