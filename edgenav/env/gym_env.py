"""``ObjectNavEnv``: Habitat ObjectNav (challenge 2022 task) as a ``gymnasium.Env``.

World state and measures come from ``episodes.EpisodeSim`` (motion without sliding, STOP,
500-step limit, Success/SPL/SoftSPL/DistanceToGoal); this module adds the sensors with
Habitat's keys and dtypes (rgb, depth, semantic from the raycaster; objectgoal, gps, compass)
and the gymnasium interface. The reward is habitat-lab's DD-PPO ObjectNav reward.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from edgenav.env.episodes import MAX_EPISODE_STEPS, Episode, EpisodeDataset, EpisodeSim
from edgenav.env.expert import GreedyGeodesicFollower
from edgenav.env.render import CameraConfig, Geometry, Raycaster
from edgenav.env.scene import ACTIONS, GOAL_CATEGORIES, STOP, wrap_angle
from edgenav.errors import EdgeNavError

SLACK_REWARD = -1e-3  # habitat-lab rl config: slack_reward
SUCCESS_REWARD = 2.5  # habitat-lab rl config: success_reward
INFO_KEYS = {  # info key -> EpisodeSim measure uuid
    "success": "success",
    "spl": "spl",
    "soft_spl": "soft_spl",
    "distance_to_goal": "distance_to_goal",
    "steps": "num_steps",
    "collisions": "collisions",
}


@dataclass(frozen=True)
class EnvConfig:
    camera: CameraConfig = field(default_factory=CameraConfig)
    max_episode_steps: int = MAX_EPISODE_STEPS


def observation_space(camera: CameraConfig) -> spaces.Dict:
    """Habitat's ObjectNav sensor suite: keys, shapes and dtypes."""
    h, w = camera.height, camera.width
    hi_depth = 1.0 if camera.normalize_depth else camera.max_depth
    return spaces.Dict(
        {
            "rgb": spaces.Box(0, 255, (h, w, 3), np.uint8),
            "depth": spaces.Box(0.0, hi_depth, (h, w, 1), np.float32),
            "semantic": spaces.Box(0, np.iinfo(np.int32).max, (h, w, 1), np.int32),
            "objectgoal": spaces.Box(0, len(GOAL_CATEGORIES) - 1, (1,), np.int64),
            "gps": spaces.Box(np.finfo(np.float32).min, np.finfo(np.float32).max, (2,), np.float32),
            "compass": spaces.Box(-np.pi, np.pi, (1,), np.float32),
        }
    )


class ObjectNavEnv(gym.Env):
    """One agent in an episode dataset. ``reset(options={"episode": Episode | id})`` picks the
    episode; without one, an episode is drawn with the env's seeded ``np_random``."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 8}

    def __init__(
        self,
        dataset: EpisodeDataset | str | Path,
        config: EnvConfig | None = None,
        render_mode: str | None = None,
        casters: dict[str, Raycaster] | None = None,
    ):
        """``casters``: per-scene raycasters to share between envs of one camera config."""
        self.dataset = dataset if isinstance(dataset, EpisodeDataset) else EpisodeDataset(dataset)
        if not self.dataset.episodes:
            raise EdgeNavError(f"{self.dataset.path}: no episodes")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise EdgeNavError(f"render_mode {render_mode!r} not in {self.metadata}")
        self.config = config or EnvConfig()
        self.render_mode = render_mode
        self.observation_space = observation_space(self.config.camera)
        self.action_space = spaces.Discrete(len(ACTIONS))
        self._by_id = {ep.episode_id: ep for ep in self.dataset.episodes}
        self._casters = {} if casters is None else casters
        self.sim: EpisodeSim | None = None
        self._follower: GreedyGeodesicFollower | None = None
        self._last_obs: dict | None = None
        self.reset_timers()

    # ---- gymnasium API ---------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        ep = self._choose(options or {})
        scene = self.dataset.scene(ep.scene_id)
        self.sim = EpisodeSim(scene, self.dataset.goal_field(ep), ep, self.config.max_episode_steps)
        self._follower = None
        self._start = (*self.sim.position, self.sim.yaw)
        obs = self._observe()
        self._dist = self.sim.metrics["distance_to_goal"]
        return obs, self._info()

    def step(self, action):
        t0, c0 = time.perf_counter(), time.process_time()
        if self.sim is None:
            raise EdgeNavError("ObjectNavEnv.step() called before reset()")
        if not (isinstance(action, int | np.integer) and 0 <= action < len(ACTIONS)):
            raise EdgeNavError(f"action {action!r} is not one of {dict(enumerate(ACTIONS))}")
        self.sim.step(int(action))  # raises after the episode ended
        obs = self._observe()
        m = self.sim.metrics
        dist = m["distance_to_goal"]
        progress = self._dist - dist if math.isfinite(self._dist - dist) else 0.0
        reward = SLACK_REWARD + progress + SUCCESS_REWARD * m["success"]
        self._dist = dist
        terminated = self.sim.is_stop_called
        truncated = not terminated and self.sim.steps >= self.sim.max_steps
        self._steps += 1
        self._time_s += time.perf_counter() - t0
        self._cpu_s += time.process_time() - c0
        return obs, float(reward), terminated, truncated, self._info()

    def render(self):
        """rgb_array: the agent's last RGB frame (Habitat's ``env.render("rgb")``)."""
        return None if self._last_obs is None else self._last_obs["rgb"].copy()

    # ---- helpers ---------------------------------------------------------------------------
    def _choose(self, options: dict) -> Episode:
        ep = options.get("episode")
        if ep is None:
            return self.dataset.episodes[int(self.np_random.integers(len(self.dataset)))]
        if isinstance(ep, Episode):
            return ep
        if ep not in self._by_id:
            raise EdgeNavError(f"{self.dataset.path}: no episode with id {ep!r}")
        return self._by_id[ep]

    def caster(self, scene_id: str) -> Raycaster:
        """The scene's raycaster (built once per scene)."""
        if scene_id not in self._casters:
            scene = self.dataset.scene(scene_id)
            self._casters[scene_id] = Raycaster(Geometry.from_scene(scene), self.config.camera)
        return self._casters[scene_id]

    def _observe(self) -> dict[str, np.ndarray]:
        sim = self.sim
        x, z = sim.position
        caster = self.caster(sim.episode.scene_id)  # built once per scene, not timed as render
        t0 = time.perf_counter()
        obs = caster.render(x, z, sim.yaw)
        self._render_s += time.perf_counter() - t0
        self._renders += 1
        obs["objectgoal"] = np.array([sim.episode.category], np.int64)
        obs["gps"], obs["compass"] = self._gps_compass(x, z, sim.yaw)
        self._last_obs = obs
        return obs

    def _gps_compass(self, x: float, z: float, yaw: float) -> tuple[np.ndarray, np.ndarray]:
        """EpisodicGPSSensor (dimensionality 2) and EpisodicCompassSensor.

        gps = [-z', x'] with (x', z') the displacement rotated into the start frame, i.e.
        [metres forward, metres right] of the start pose; compass = yaw - start yaw.
        """
        x0, z0, yaw0 = self._start
        dx, dz = x - x0, z - z0
        c, s = math.cos(yaw0), math.sin(yaw0)
        xl, zl = c * dx - s * dz, s * dx + c * dz  # R_y(-yaw0) applied to the displacement
        gps = np.array([-zl, xl], np.float32)
        return gps, np.array([wrap_angle(yaw - yaw0)], np.float32)

    def _info(self) -> dict:
        m = self.sim.metrics
        info = {k: float(m[uuid]) for k, uuid in INFO_KEYS.items()}
        info["collided"] = bool(self.sim.collided)
        info["episode_id"] = self.sim.episode.episode_id
        return info

    # ---- oracle and timing -----------------------------------------------------------------
    def expert_action(self) -> int:
        """The greedy geodesic follower's action from the current state (OracleAgent)."""
        if self.sim is None:
            raise EdgeNavError("ObjectNavEnv.expert_action() called before reset()")
        if self._follower is None:
            self._follower = GreedyGeodesicFollower(self.sim.scene, self.sim.field.distance)
        if self.sim.done:
            return STOP
        return self._follower.next_action(*self.sim.position, self.sim.yaw)

    def reset_timers(self) -> None:
        self._time_s = self._cpu_s = self._render_s = 0.0
        self._steps = self._renders = 0

    def timing(self) -> dict[str, float]:
        """steps_per_s (steps per second of wall time inside step(): motion, measures and
        all sensors), the same in process CPU time (what one core gives on a shared machine)
        and render_ms_mean (raycaster wall time per frame, resets included)."""
        return {
            "steps_per_s": self._steps / self._time_s if self._time_s else 0.0,
            "steps_per_s_cpu": self._steps / self._cpu_s if self._cpu_s else 0.0,
            "render_ms_mean": 1e3 * self._render_s / self._renders if self._renders else 0.0,
        }
