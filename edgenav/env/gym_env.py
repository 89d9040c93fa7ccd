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

from edgenav.env.egomap import EgoMap, EgoMapConfig
from edgenav.env.episodes import MAX_EPISODE_STEPS, Episode, EpisodeDataset, EpisodeSim
from edgenav.env.expert import GreedyGeodesicFollower
from edgenav.env.frontier import FrontierExpert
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


class GeodesicExpert:
    """habitat-sim's greedy geodesic follower on the episode's goal field (privileged)."""

    needs_map = False

    def __init__(self, env: ObjectNavEnv):
        self.follower = GreedyGeodesicFollower(env.sim.scene, env.sim.field.distance)

    def observe(self, env: ObjectNavEnv, obs: dict) -> None:
        pass

    def act(self, env: ObjectNavEnv) -> int:
        return self.follower.next_action(*env.sim.position, env.sim.yaw)


class MapFrontierExpert:
    """The frontier expert (frontier.py) on the env's own egocentric map: sees what the agent
    has seen, so the student can follow it."""

    needs_map = True

    def __init__(self, env: ObjectNavEnv):
        ep = env.sim.episode
        self.expert = FrontierExpert(env.dataset.grid(ep.scene_id), env.sim.field)

    def observe(self, env: ObjectNavEnv, obs: dict) -> None:
        self.expert.look(obs["semantic"], obs["depth"])

    def act(self, env: ObjectNavEnv) -> int:
        return self.expert.next_action(env.sim, env.egomap)


EXPERTS = {"geodesic": GeodesicExpert, "frontier": MapFrontierExpert}


@dataclass(frozen=True)
class EnvConfig:
    """``egomap``: add the agent's egocentric map (egomap.py) to the observations;
    ``expert``: which ``EXPERTS`` entry ``expert_action`` asks."""

    camera: CameraConfig = field(default_factory=CameraConfig)
    max_episode_steps: int = MAX_EPISODE_STEPS
    egomap: EgoMapConfig | None = None
    expert: str = "geodesic"

    def __post_init__(self) -> None:
        if self.expert not in EXPERTS:
            raise EdgeNavError(f"unknown expert {self.expert!r}; valid: {', '.join(EXPERTS)}")


def observation_space(camera: CameraConfig, egomap: EgoMapConfig | None = None) -> spaces.Dict:
    """Habitat's ObjectNav sensor suite: keys, shapes and dtypes (+ the egomap if configured)."""
    h, w = camera.height, camera.width
    hi_depth = 1.0 if camera.normalize_depth else camera.max_depth
    extra = {}
    if egomap is not None:
        extra["egomap"] = spaces.Box(0, 255, (egomap.size, egomap.size, egomap.channels), np.uint8)
    return spaces.Dict(
        {
            "rgb": spaces.Box(0, 255, (h, w, 3), np.uint8),
            "depth": spaces.Box(0.0, hi_depth, (h, w, 1), np.float32),
            "semantic": spaces.Box(0, np.iinfo(np.int32).max, (h, w, 1), np.int32),
            "objectgoal": spaces.Box(0, len(GOAL_CATEGORIES) - 1, (1,), np.int64),
            "gps": spaces.Box(np.finfo(np.float32).min, np.finfo(np.float32).max, (2,), np.float32),
            "compass": spaces.Box(-np.pi, np.pi, (1,), np.float32),
            **extra,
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
        self.observation_space = observation_space(self.config.camera, self.config.egomap)
        self.action_space = spaces.Discrete(len(ACTIONS))
        self._by_id = {ep.episode_id: ep for ep in self.dataset.episodes}
        self._casters = {} if casters is None else casters
        self.sim: EpisodeSim | None = None
        self._expert = None
        needs_map = self.config.egomap is not None or EXPERTS[self.config.expert].needs_map
        self.egomap = EgoMap(self.config.egomap, self.config.camera) if needs_map else None
        self._last_obs: dict | None = None
        self.reset_timers()

    # ---- gymnasium API ---------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if options is not None and not isinstance(options, dict):
            raise EdgeNavError(f"reset(options={options!r}): options must be a dict or None")
        super().reset(seed=seed)
        ep = self._choose(options or {})
        scene = self.dataset.scene(ep.scene_id)
        self.sim = EpisodeSim(scene, self.dataset.goal_field(ep), ep, self.config.max_episode_steps)
        self._expert = None
        if self.egomap is not None:
            self.egomap.reset()
        self._start = (*self.sim.position, self.sim.yaw)
        obs = self._observe()
        self._dist = self.sim.metrics["distance_to_goal"]
        return obs, self._info()

    def step(self, action):
        t0, c0 = time.perf_counter(), time.process_time()
        if self.sim is None:
            raise EdgeNavError("ObjectNavEnv.step() called before reset()")
        integer = isinstance(action, int | np.integer) and not isinstance(action, bool)
        if not (integer and 0 <= action < len(ACTIONS)):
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
        if self.egomap is not None:
            self.egomap.update(obs)
            if self.config.egomap is not None:
                obs["egomap"] = self.egomap.crop()
        if self._expert is not None:
            self._expert.observe(self, obs)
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
        info["clearance"] = float(self.sim.scene.edge_clearance(*self.sim.position))
        info["episode_id"] = self.sim.episode.episode_id
        return info

    # ---- oracle and timing -----------------------------------------------------------------
    def expert_action(self) -> int:
        """The configured expert's action from the current state (OracleAgent, DAgger labels).

        The expert is built at its first call in an episode and then sees every observation;
        a frontier expert first called mid-episode starts from the map built so far."""
        if self.sim is None:
            raise EdgeNavError("ObjectNavEnv.expert_action() called before reset()")
        if self.sim.done:
            return STOP
        if self._expert is None:
            self._expert = EXPERTS[self.config.expert](self)
            self._expert.observe(self, self._last_obs)
        return self._expert.act(self)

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
