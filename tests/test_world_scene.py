"""Scene model and Habitat motion: heading convention, no-sliding forward steps, storage."""

import math

import numpy as np
import pytest

from edgenav.env.scene import (
    FORWARD_SAMPLE_M,
    MOVE_FORWARD,
    TURN_LEFT,
    TURN_RIGHT,
    Instance,
    Scene,
    heading,
    move_forward,
    quaternion_to_yaw,
    turn,
    wrap_angle,
    yaw_to_quaternion,
)
from edgenav.errors import EdgeNavError


def box_room(width_m=6.0, depth_m=4.0, wall_cells=2) -> Scene:
    """An empty room with walls on the border; origin (0, 0)."""
    rows, cols = round(depth_m / 0.05), round(width_m / 0.05)
    occ = np.zeros((rows, cols), bool)
    occ[:wall_cells], occ[-wall_cells:], occ[:, :wall_cells], occ[:, -wall_cells:] = (True,) * 4
    inst = Instance(1, "bed", 1, (1.0, 1.0, 2.0, 2.0), (0.0, 0.5), "bedroom_0", (200, 10, 10))
    segs = np.array([[1, 1, 2, 1]], np.float32)
    return Scene(
        "box", "test", (0.0, 0.0), occ, segs, np.array([1]), np.array([[0, 0.5]]), [inst], []
    )


def test_heading_convention_and_turns():
    assert heading(0.0) == pytest.approx((0.0, -1.0))  # forward is -z
    assert heading(math.pi / 2) == pytest.approx((-1.0, 0.0))  # +90 deg yaw faces -x
    assert turn(0.0, TURN_LEFT) == pytest.approx(math.radians(30))
    assert turn(0.0, TURN_RIGHT) == pytest.approx(-math.radians(30))
    yaw = 0.0
    for _ in range(6):
        yaw = turn(yaw, TURN_LEFT)
    assert yaw == pytest.approx(math.pi)  # wrapped into (-pi, pi]
    assert wrap_angle(-math.pi) == pytest.approx(math.pi)
    for y in (-3.0, -0.5, 0.0, 1.0, 3.1):
        q = yaw_to_quaternion(y)
        assert np.linalg.norm(q) == pytest.approx(1.0)
        assert quaternion_to_yaw(q) == pytest.approx(y)


def test_forward_step_in_free_space_is_exact():
    s = box_room()
    x, z, collided = move_forward(s, 3.0, 2.0, math.radians(40))
    assert not collided
    assert math.hypot(x - 3.0, z - 2.0) == pytest.approx(0.25)
    assert (x - 3.0, z - 2.0) == pytest.approx(tuple(0.25 * v for v in heading(math.radians(40))))


def test_forward_into_wall_stops_at_last_free_sample_without_sliding():
    s = box_room()
    # Navigable ends 0.1 (wall) + 0.2 (eroded radius) from the border: x in (0.3, 5.7).
    yaw = math.radians(-70)  # heading mostly +x, a little -z
    x0, z0 = 5.6, 2.0
    x, z, collided = move_forward(s, x0, z0, yaw)
    assert collided
    assert s.is_navigable(x, z)
    dx, dz = heading(yaw)
    t = math.hypot(x - x0, z - z0)
    assert (x - x0, z - z0) == pytest.approx((dx * t, dz * t))  # stays on the heading: no sliding
    assert t < 0.25
    nx, nz = x + dx * FORWARD_SAMPLE_M, z + dz * FORWARD_SAMPLE_M
    assert not s.is_navigable(nx, nz)  # the next sample is blocked
    # Facing the wall from its edge: no motion at all.
    x2, z2, collided2 = move_forward(s, x, z, yaw)
    assert collided2 and (x2, z2) == (x, z)


def test_navigable_is_eroded_and_cells_round_trip():
    s = box_room()
    assert not s.is_navigable(0.29, 2.0) and s.is_navigable(0.32, 2.0)
    r, c = s.world_to_cell(1.23, 2.71)
    x, z = s.cell_to_world(r, c)
    assert abs(x - 1.23) <= 0.025 and abs(z - 2.71) <= 0.025
    assert s.semantic_categories().tolist() == [-1, 1]
    assert MOVE_FORWARD == 1


def test_save_load_round_trip_and_corrupt_file(tmp_path):
    s = box_room()
    path = s.save(tmp_path / "box.npz")
    t = Scene.load(path)
    assert np.array_equal(t.occupancy, s.occupancy) and np.array_equal(t.navigable, s.navigable)
    assert np.array_equal(t.segments, s.segments) and t.instances == s.instances
    bad = tmp_path / "bad.npz"
    bad.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])
    with pytest.raises(EdgeNavError, match="bad.npz"):
        Scene.load(bad)
    with pytest.raises(EdgeNavError, match="missing.npz"):
        Scene.load(tmp_path / "missing.npz")
