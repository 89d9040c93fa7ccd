"""ObjectNavEnv, the vector env and the agents on a small generated dataset."""

import math
import warnings

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from edgenav.env.agents import Agent, OracleAgent, RandomAgent, evaluate, run_episode
from edgenav.env.episodes import EpisodeDataset, generate_dataset
from edgenav.env.gym_env import EnvConfig, ObjectNavEnv
from edgenav.env.render import CameraConfig
from edgenav.env.scene import MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT, quaternion_to_yaw
from edgenav.env.vector import make_vector_env
from edgenav.errors import EdgeNavError

KEYS = {"rgb", "depth", "semantic", "objectgoal", "gps", "compass"}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("objectnav")
    paths = generate_dataset(
        out, families=("apartment",), scenes_per_split={"test": 1}, episodes_per_scene=8, seed=3
    )
    return EpisodeDataset(paths["test"])


@pytest.fixture
def env(dataset):
    return ObjectNavEnv(dataset)


def test_observations_have_habitat_keys_dtypes_and_fit_the_space(env):
    obs, info = env.reset(seed=0)
    for action in (MOVE_FORWARD, TURN_LEFT, MOVE_FORWARD, TURN_RIGHT):
        assert set(obs) == KEYS
        assert env.observation_space.contains(obs)
        assert obs["rgb"].dtype == np.uint8 and obs["rgb"].shape == (120, 160, 3)
        assert obs["depth"].dtype == np.float32 and obs["depth"].shape == (120, 160, 1)
        assert obs["semantic"].dtype == np.int32 and obs["semantic"].shape == (120, 160, 1)
        assert obs["objectgoal"].dtype == np.int64 and obs["objectgoal"].shape == (1,)
        assert obs["gps"].dtype == np.float32 and obs["compass"].dtype == np.float32
        assert set(info) >= {"success", "spl", "soft_spl", "distance_to_goal", "steps"}
        obs, _, _, _, info = env.step(action)
    scene = env.sim.scene
    assert obs["semantic"].max() <= len(scene.instances)  # ids of this scene's instances
    assert int(obs["objectgoal"][0]) == env.sim.episode.category


def test_gymnasium_env_checker_passes(dataset):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # checker hints (no spec), not failures
        check_env(ObjectNavEnv(dataset, EnvConfig(CameraConfig(width=32, height=24))))


def test_stop_ends_episode_and_step_after_end_is_an_error(env):
    env.reset(seed=1)
    _, _, terminated, truncated, info = env.step(STOP)
    assert terminated and not truncated and info["steps"] == 1 and info["success"] == 0.0
    with pytest.raises(EdgeNavError, match="ended"):
        env.step(TURN_LEFT)


def test_500_step_limit_counts_every_action(env):
    env.reset(seed=2)
    for _ in range(499):
        _, _, terminated, truncated, _ = env.step(TURN_LEFT)
        assert not (terminated or truncated)
    _, _, terminated, truncated, info = env.step(TURN_LEFT)
    assert truncated and not terminated and info["steps"] == 500


def test_collision_stops_motion_and_sets_collided(env):
    env.reset(seed=3)
    moved = []
    for _ in range(200):
        before = np.array(env.sim.position)
        _, _, _, _, info = env.step(MOVE_FORWARD)
        moved.append(np.linalg.norm(np.array(env.sim.position) - before))
        if info["collided"]:
            break
    assert info["collided"] and moved[-1] < 0.25 - 1e-6  # stopped short, no sliding
    assert all(abs(m - 0.25) < 1e-6 for m in moved[:-1])
    x, z = env.sim.position
    assert env.sim.scene.is_navigable(x, z)
    _, _, _, _, info2 = env.step(MOVE_FORWARD)  # pressing on: still blocked
    assert info2["collided"] and info2["collisions"] == info["collisions"] + 1
    assert np.linalg.norm(np.array(env.sim.position) - (x, z)) < 0.025 + 1e-6


def test_gps_compass_are_relative_to_the_start(env, dataset):
    for ep in dataset.episodes:  # an episode whose first left-turned step is free
        obs, _ = env.reset(options={"episode": ep.episode_id})
        np.testing.assert_array_equal(obs["gps"], 0.0)
        np.testing.assert_array_equal(obs["compass"], 0.0)
        env.step(TURN_LEFT)
        obs, _, _, _, info = env.step(MOVE_FORWARD)
        if not info["collided"]:
            break
    assert not info["collided"]
    assert obs["compass"][0] == pytest.approx(math.radians(30), abs=1e-6)
    # gps = [forward, right] in the start frame: turned 30 deg left, then 0.25 m forward.
    expected = [0.25 * math.cos(math.radians(30)), -0.25 * math.sin(math.radians(30))]
    np.testing.assert_allclose(obs["gps"], expected, atol=1e-5)
    for _ in range(5):
        obs, *_ = env.step(TURN_LEFT)
    assert obs["compass"][0] == pytest.approx(math.pi, abs=1e-6)  # (-pi, pi]: +pi kept
    obs, *_ = env.step(TURN_LEFT)
    assert obs["compass"][0] == pytest.approx(-math.radians(150), abs=1e-6)


def test_reset_picks_the_requested_episode_and_rejects_bad_input(env, dataset):
    ep = dataset.episodes[3]
    env.reset(options={"episode": ep.episode_id})
    assert env.sim.episode is ep
    assert env.sim.yaw == pytest.approx(quaternion_to_yaw(ep.start_rotation))
    with pytest.raises(EdgeNavError, match="no episode"):
        env.reset(options={"episode": "nope"})
    for bad in ("bad", ["episode"], 3):  # raised AttributeError from inside reset
        with pytest.raises(EdgeNavError, match=r"options must be a dict"):
            env.reset(options=bad)
    env.reset(seed=0)
    with pytest.raises(EdgeNavError, match="action"):
        env.step(7)
    steps = env.sim.steps
    for bad in (True, False, np.True_, 1.0):  # True was taken as action 1 (MOVE_FORWARD)
        with pytest.raises(EdgeNavError, match="action"):
            env.step(bad)
    assert env.sim.steps == steps
    first = env.reset(seed=5)[0]
    again = env.reset(seed=5)[0]
    np.testing.assert_array_equal(first["rgb"], again["rgb"])  # same seed, same episode


def test_vector_env_equals_single_envs_stepped_alike(dataset):
    n = 3
    venv = make_vector_env(dataset, n)
    singles = [ObjectNavEnv(dataset) for _ in range(n)]
    seeds = [11, 12, 13]
    vobs, _ = venv.reset(seed=seeds)
    sobs = [e.reset(seed=s)[0] for e, s in zip(singles, seeds, strict=True)]
    actions = np.random.default_rng(0).choice([MOVE_FORWARD, TURN_LEFT, TURN_RIGHT], (15, n))
    for step_actions in actions:
        for key in KEYS:
            np.testing.assert_array_equal(vobs[key], np.stack([o[key] for o in sobs]))
        vobs, vrew, vterm, _, _ = venv.step(step_actions)
        outs = [e.step(int(a)) for e, a in zip(singles, step_actions, strict=True)]
        sobs = [o[0] for o in outs]
        np.testing.assert_allclose(vrew, [o[1] for o in outs])
        assert not vterm.any()
    venv.close()


def test_oracle_succeeds_and_random_agent_fails(env, dataset):
    eps = dataset.episodes[:4]
    oracle = evaluate(OracleAgent(env), env, eps)
    assert oracle["episodes"] == 4
    assert oracle["success_rate"] == 1.0 and oracle["spl"] > 0.8
    assert oracle["steps_per_s"] > 0 and oracle["render_ms_mean"] > 0
    rand = evaluate(RandomAgent(seed=0), env, dataset.episodes)
    assert rand["success_rate"] == 0.0 and rand["steps"] < 10  # STOPs within a few steps
    assert isinstance(RandomAgent(), Agent) and isinstance(OracleAgent(env), Agent)


def test_goal_is_seen_from_its_view_points(env, dataset):
    """WORLD's view points (line of sight) and the renderer agree: the goal is in view."""
    ep = dataset.episodes[0]
    key = f"{ep.scene_id.split('/')[-1]}_{ep.object_category}"
    env.reset(options={"episode": ep.episode_id})
    caster = env.caster(ep.scene_id)
    seen = []
    for goal in dataset.goals_by_category[key]:
        for vp in goal["view_points"][::7]:
            x, _, z = vp["agent_state"]["position"]
            sem = caster.render(x, z, quaternion_to_yaw(vp["agent_state"]["rotation"]))["semantic"]
            seen.append(bool((sem == goal["object_id"]).any()))
    assert len(seen) >= 3 and np.mean(seen) >= 0.9


def test_run_episode_and_render_mode(dataset):
    env = ObjectNavEnv(dataset, render_mode="rgb_array")
    info = run_episode(RandomAgent(seed=1), env, dataset.episodes[0])
    assert info["steps"] >= 1 and env.render().shape == (120, 160, 3)
    with pytest.raises(EdgeNavError, match="render_mode"):
        ObjectNavEnv(dataset, render_mode="human")
