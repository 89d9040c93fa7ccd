"""The egocentric map: built from the agent's own sensors, in the right place, and the frontier."""

import math

import numpy as np
import pytest

from edgenav.env.egomap import CHANNELS, EgoMap, EgoMapConfig
from edgenav.env.episodes import EpisodeDataset, generate_dataset
from edgenav.env.gym_env import EnvConfig, ObjectNavEnv
from edgenav.env.render import CameraConfig, Geometry, Raycaster
from edgenav.env.scene import MOVE_FORWARD, TURN_LEFT
from edgenav.errors import EdgeNavError

WALL_Z = -2.0  # a wall 2 m ahead of an agent at the origin facing -z (yaw 0)


def wall_frame(yaw: float = 0.0) -> dict:
    """One frame of a single long wall at z = -2 (x in [-5, 5]), agent at the origin."""
    geo = Geometry(segments=[[-5, WALL_Z, 5, WALL_Z]], instance_ids=[1], bands=[[0, 2.5]],
                   colours=[[0, 0, 0], [200, 30, 30]])  # fmt: skip
    obs = Raycaster(geo, CameraConfig()).render(0.0, 0.0, yaw)
    obs["gps"] = np.zeros(2, np.float32)
    obs["compass"] = np.array([yaw], np.float32)
    return obs


def channel(crop: np.ndarray, name: str, scale: int = 0) -> np.ndarray:
    return crop[..., scale * len(CHANNELS) + CHANNELS.index(name)]


def test_a_wall_ahead_lands_two_metres_ahead_in_red_and_floor_before_it_is_explored():
    m = EgoMap()
    m.update(wall_frame())
    crop = m.crop()
    size = m.config.size
    assert crop.shape == (size, size, m.config.channels) and crop.dtype == np.uint8
    obstacle = channel(crop, "obstacle")
    rows, cols = np.nonzero(obstacle)
    centre = size // 2
    ahead_m = (centre - rows - 0.5) * m.config.scales_m[0]  # crop row 0 is farthest ahead
    assert len(rows) > 10 and np.all(np.abs(ahead_m - 2.0) <= 0.25)
    assert np.all(channel(crop, "red")[rows, cols] > 100)  # the wall's colour, shaded
    explored = channel(crop, "explored")
    assert explored[centre - 5, centre] == 255  # 1 m ahead: carved free (below the image)
    assert explored[centre + 5, centre] == 0  # 1 m behind: never seen
    assert channel(crop, "visited")[centre, centre] == 255


def test_turning_rotates_the_crop_with_the_agent():
    m = EgoMap()
    m.update(wall_frame())
    obs = wall_frame(yaw=math.pi / 2)  # turned left: the wall is now on the right
    obs["rgb"][:] = 0  # this frame sees no wall (it looks down -x): only memory remains
    obs["depth"][:] = 1.0
    m.update(obs)
    rows, cols = np.nonzero(channel(m.crop(), "obstacle"))
    centre = m.config.size // 2
    right_m = (cols - centre + 0.5) * m.config.scales_m[0]
    assert len(cols) > 10 and np.all(np.abs(right_m - 2.0) <= 0.25)


def test_the_plan_channel_leads_to_the_frontier_and_never_beyond_the_wall():
    m = EgoMap()
    m.update(wall_frame())
    plan = channel(m.crop(), "plan")
    centre = m.config.size // 2
    assert plan[centre, centre] > 0 and m.plan is not None and not m.plan.look
    rows, cols = np.nonzero(plan)
    ahead_m = (centre - rows - 0.5) * m.config.scales_m[0]
    assert ahead_m.max() < 2.1  # nothing beyond the wall is explored, so no plan there
    assert len(np.unique(plan[plan > 0])) > 3  # a path-cost field, not a mask
    seen = channel(m.crop(), "explored") > 0
    brightest = np.argwhere(plan == plan.max())
    near_unseen = [not seen[max(r - 1, 0) : r + 2, max(c - 1, 0) : c + 2].all()
                   for r, c in brightest]  # fmt: skip
    assert any(near_unseen)  # brightest at the frontier: next to what was never seen


def test_a_blocked_forward_step_marks_an_obstacle_ahead():
    m = EgoMap()
    obs = wall_frame()
    obs["depth"][:] = 0.0  # too close to see: only odometry tells
    m.update(obs)
    before = channel(m.crop(), "obstacle").copy()
    m.update(obs)  # same pose again after a step: the forward was blocked
    after = channel(m.crop(), "obstacle")
    centre = m.config.size // 2
    assert not before[centre - 2, centre] and after[centre - 2, centre] == 255


def test_config_and_missing_sensors_are_one_line_errors():
    with pytest.raises(EdgeNavError, match="size"):
        EgoMapConfig(size=7)
    with pytest.raises(EdgeNavError, match="gps"):
        EgoMap().update({"rgb": np.zeros((120, 160, 3), np.uint8)})


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("egomap")
    paths = generate_dataset(out, ("apartment",), {"test": 1}, 4, seed=5)
    return EpisodeDataset(paths["test"])


def test_env_adds_the_map_to_its_observations_and_space(dataset):
    env = ObjectNavEnv(dataset, EnvConfig(egomap=EgoMapConfig()))
    obs, _ = env.reset(seed=0)
    for action in (TURN_LEFT, MOVE_FORWARD):
        assert env.observation_space.contains(obs)
        obs, *_ = env.step(action)
    assert obs["egomap"].shape == (32, 32, 16) and channel(obs["egomap"], "explored").any()
    assert "egomap" not in ObjectNavEnv(dataset).reset(seed=0)[0]  # off by default
