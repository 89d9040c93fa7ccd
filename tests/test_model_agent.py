"""The LAM as a Habitat agent in the real env: history, vector env, depth traces, calibration."""

import numpy as np
import pytest
from test_model_common import one_thread  # noqa: F401  (autouse fixture)

from edgenav.env.agents import Agent, run_episode
from edgenav.env.episodes import EpisodeDataset, generate_dataset
from edgenav.env.gym_env import ObjectNavEnv
from edgenav.env.vector import make_vector_env
from edgenav.model.agent import LAMAgent, expert_observations
from edgenav.model.evaluate import env_config
from edgenav.model.lam import HISTORY, build_lam
from edgenav.model.policies import make_policy
from edgenav.model.variants import build_variant, calibration_batches
from orin_emu.workload import read_depth_trace


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("objectnav")
    paths = generate_dataset(
        out, families=("apartment",), scenes_per_split={"test": 1}, episodes_per_scene=4, seed=3
    )
    return EpisodeDataset(paths["test"])


@pytest.fixture(scope="module")
def lam():
    return build_lam("nano")


def test_agent_plays_an_episode_and_writes_a_depth_trace(dataset, lam, tmp_path):
    agent = LAMAgent(lam, make_policy("dee", tau=1.2))
    assert isinstance(agent, Agent)
    env = ObjectNavEnv(dataset, env_config())  # the LAM's env: Habitat sensors + egomap
    info = run_episode(agent, env, seed=0)
    assert len(agent.exit_layers) == info["steps"] >= 1
    assert set(agent.exit_layers) <= {6, 12, 18, 24}
    trace = agent.write_depth_trace(tmp_path / "depth.txt")
    assert read_depth_trace(trace, 24).tolist() == agent.exit_layers  # what emulate reads


def test_vector_env_batch_keeps_per_env_history(dataset, lam):
    envs = make_vector_env(dataset, 3, env_config())
    obs, _ = envs.reset(seed=0)
    agent = LAMAgent(lam, make_policy("none"), num_envs=3)
    taken = []
    for _ in range(2):
        actions, extras = agent.act_batch(obs)
        assert extras["entropy"].shape == (3, 4) and extras["exit_layer"].tolist() == [24] * 3
        taken.append(actions)
        obs, *_ = envs.step(actions)
    assert agent.history.shape == (3, HISTORY)
    assert np.array_equal(agent.history[:, -2:], np.stack(taken, 1))
    assert (agent.history[:, :2] == -1).all()
    agent.reset([1])
    assert (agent.history[1] == -1).all() and len(agent.exit_layers) == 6


def test_expert_frames_calibrate_int8(dataset):
    obs, actions = expert_observations(ObjectNavEnv(dataset, env_config()), steps=8, seed=1)
    assert obs["rgb"].shape == (8, 120, 160, 3) and obs["prev_actions"].shape == (8, HISTORY)
    assert set(actions.tolist()) <= {0, 1, 2, 3}
    assert obs["prev_actions"][1, -1] == actions[0] or obs["prev_actions"][1, -1] == -1
    lam = build_variant("int8-ptq", calib=calibration_batches(build_lam("nano"), observations=obs))
    out = lam.act(lam.prepare(obs), make_policy("none"))
    assert out.action.shape == (8,)
