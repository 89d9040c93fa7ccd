"""ObjectNav episodes: Habitat's start rules, the ObjectNav v1 JSON layout (gzipped), loading
with validation, and ``EpisodeSim``, the world-only state of one running episode.

Layout of a generated dataset (``generate_dataset``)::

    out_dir/scenes/<scene_id>.npz         one small data file per scene (scene.py)
    out_dir/<split>.json.gz               {"goals_by_category": {"<scene>.npz_<category>": [...]},
                                           "episodes": [...], "category_to_task_category_id": ...}

``scene_id`` in an episode is the scene path relative to the JSON file's folder, like
Habitat's scene paths relative to its scenes dir; goal keys use the scene file's base name as
habitat-lab does. Splits use disjoint scenes (different seeds and ids).

Start rules (habitat-lab's ObjectNav generator): the start is on an island of radius
>= 1.5 m, the geodesic distance to the nearest view point is in [1, 30] m, and a
geodesic/Euclidean ratio below 1.05 is accepted only with probability 20 (ratio - 0.98)^2;
the yaw is uniform.
"""

from __future__ import annotations

import gzip
import json
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from edgenav.env.floorplan import generate_scene, get_family
from edgenav.env.geodesic import GoalField, NavGrid, distance_at
from edgenav.env.metrics import Measurements
from edgenav.env.scene import (
    CATEGORY_ID,
    GOAL_CATEGORIES,
    MOVE_FORWARD,
    STOP,
    TURN_LEFT,
    TURN_RIGHT,
    Scene,
    move_forward,
    quaternion_to_yaw,
    turn,
    yaw_to_quaternion,
)
from edgenav.errors import EdgeNavError
from orin_emu.atomic import atomic_write

MIN_GEODESIC_M, MAX_GEODESIC_M = 1.0, 30.0
GEO_EUCLID_RATIO = 1.05
MIN_ISLAND_RADIUS_M = 1.5
MAX_EPISODE_STEPS = 500
SPLITS = ("train", "val", "test")
_SAMPLE_TRIES = 200


@dataclass
class Episode:
    episode_id: str
    scene_id: str
    start_position: list[float]
    start_rotation: list[float]  # quaternion [x, y, z, w]
    object_category: str
    info: dict = field(default_factory=dict)

    @property
    def category(self) -> int:
        return CATEGORY_ID[self.object_category]

    @property
    def start_yaw(self) -> float:
        return quaternion_to_yaw(self.start_rotation)


# ---- generation -----------------------------------------------------------------------------
def _goals(scene: Scene, grid: NavGrid, category: int) -> list[dict]:
    """Habitat ObjectNav goals of one category (instances with at least one view point)."""
    goals = []
    for inst in scene.goal_instances(category):
        vps = grid.view_points(inst)
        if len(vps) == 0:
            continue
        x, z = scene.cell_to_world(vps[:, 0], vps[:, 1])
        cx, _, cz = inst.center
        view_points = [
            {
                "agent_state": {
                    "position": [round(float(a), 3), 0.0, round(float(b), 3)],
                    "rotation": [
                        round(v, 4) for v in yaw_to_quaternion(math.atan2(-(cx - a), -(cz - b)))
                    ],
                }
            }
            for a, b in zip(x, z, strict=True)
        ]
        goals.append(
            {
                "position": [round(float(v), 3) for v in inst.center],
                "object_id": inst.id,
                "object_name": f"{inst.category}_{inst.id}",
                "object_category": inst.category,
                "room_id": inst.room,
                "view_points": view_points,
            }
        )
    return goals


def goal_view_points(scene: Scene, goals: list[dict]) -> dict[int, np.ndarray]:
    """instance id -> int [K, 2] view-point cells, from the goals' JSON positions."""
    out = {}
    for g in goals:
        pos = np.array([vp["agent_state"]["position"] for vp in g["view_points"]], float)
        rows = np.floor((pos[:, 2] - scene.origin_xz[1]) / scene.cell_m).astype(np.int64)
        cols = np.floor((pos[:, 0] - scene.origin_xz[0]) / scene.cell_m).astype(np.int64)
        out[int(g["object_id"])] = np.stack([rows, cols], axis=1)
    return out


def sample_episodes(
    scene: Scene,
    grid: NavGrid,
    fields: dict[int, GoalField],
    n: int,
    rng: np.random.Generator,
    scene_path: str,
    id_prefix: str,
) -> list[Episode]:
    """``n`` episodes on one scene with Habitat's start rules (fewer only if none qualify)."""
    island_ok = grid.island_radius[scene.islands] >= MIN_ISLAND_RADIUS_M
    candidates = {}
    for cat, gf in fields.items():
        d = gf.distance
        ok = island_ok & np.isfinite(d) & (d >= MIN_GEODESIC_M) & (d <= MAX_GEODESIC_M)
        if ok.any():
            candidates[cat] = np.argwhere(ok)
    episodes: list[Episode] = []
    cats = sorted(candidates)
    for _ in range(n * _SAMPLE_TRIES):
        if len(episodes) == n or not cats:
            break
        cat = cats[int(rng.integers(len(cats)))]
        r, c = candidates[cat][int(rng.integers(len(candidates[cat])))]
        gf = fields[cat]
        x, z = (float(v) for v in scene.cell_to_world(r, c))
        geo = float(gf.distance[r, c])
        vps = np.concatenate(list(gf.view_points.values()))
        vx, vz = scene.cell_to_world(vps[:, 0], vps[:, 1])
        euclid = float(np.hypot(vx - x, vz - z).min())
        ratio = geo / max(euclid, 1e-9)
        if ratio < GEO_EUCLID_RATIO and rng.random() > 20.0 * (ratio - 0.98) ** 2:
            continue
        yaw = float(rng.uniform(-math.pi, math.pi))
        episodes.append(
            Episode(
                episode_id=f"{id_prefix}{len(episodes)}",
                scene_id=scene_path,
                start_position=[round(x, 4), 0.0, round(z, 4)],
                start_rotation=yaw_to_quaternion(yaw),
                object_category=GOAL_CATEGORIES[cat],
                info={
                    "geodesic_distance": geo,
                    "euclidean_distance": euclid,
                    "closest_goal_object_id": int(gf.nearest[r, c]),
                },
            )
        )
    return episodes


def _write_json_gz(path: Path, obj: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    data = json.dumps(obj, separators=(",", ":")).encode()
    atomic_write(path, gzip.compress(data, mtime=0))


def _scene_seed(seed: int, split: str, family: str, i: int) -> int:
    ss = np.random.SeedSequence([seed, SPLITS.index(split), sum(map(ord, family)), i])
    return int(ss.generate_state(1)[0] & 0x7FFFFFFF)


def generate_dataset(
    out_dir: str | Path,
    families: tuple[str, ...] = ("apartment", "house", "office", "cluttered"),
    scenes_per_split: dict[str, int] | None = None,
    episodes_per_scene: int = 50,
    seed: int = 0,
) -> dict[str, Path]:
    """Scenes + one gzipped ObjectNav v1 file per split; returns {split: json path}.

    ``scenes_per_split`` counts scenes per family and split (default train 8, val 2, test 3).
    """
    counts = scenes_per_split or {"train": 8, "val": 2, "test": 3}
    for fam in families:
        get_family(fam)
    out = Path(out_dir)
    paths = {}
    for split, n_scenes in counts.items():
        if split not in SPLITS:
            raise EdgeNavError(f"unknown split {split!r} (known: {', '.join(SPLITS)})")
        data = {
            "category_to_task_category_id": dict(CATEGORY_ID),
            "category_to_scene_annotation_category_id": dict(CATEGORY_ID),
            "goals_by_category": {},
            "episodes": [],
        }
        jobs = [(fam, i) for fam in families for i in range(n_scenes)]
        for fam, i in tqdm(jobs, desc=f"scenes {split}", disable=None):
            s_seed = _scene_seed(seed, split, fam, i)
            scene = generate_scene(fam, s_seed, scene_id=f"{split}-{fam}-{i:03d}")
            rel = f"scenes/{scene.scene_id}.npz"
            scene.save(out / rel)
            grid = NavGrid(scene)
            fields = {}
            for cat, name in enumerate(GOAL_CATEGORIES):
                goals = _goals(scene, grid, cat)
                if goals:
                    data["goals_by_category"][f"{scene.scene_id}.npz_{name}"] = goals
                    fields[cat] = grid.goal_field(cat, goal_view_points(scene, goals))
            rng = np.random.default_rng([s_seed, 1])
            eps = sample_episodes(
                scene, grid, fields, episodes_per_scene, rng, rel, f"{scene.scene_id}:"
            )
            data["episodes"] += [asdict(e) for e in eps]
        paths[split] = out / f"{split}.json.gz"
        _write_json_gz(paths[split], data)
    return paths


# ---- loading --------------------------------------------------------------------------------
_EPISODE_KEYS = ("episode_id", "scene_id", "start_position", "start_rotation", "object_category")


def finite_numbers(values, n: int, what: str) -> list[float]:
    """``values`` as ``n`` finite floats (not bools, not NaN or inf); ValueError naming
    ``what`` otherwise (a NaN start used to reach the expert, and the compass, as NaN)."""
    ok = isinstance(values, list | tuple) and len(values) == n
    if not ok or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in values):
        raise ValueError(f"{what} must be {n} numbers, got {values!r}")
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{what} {values!r} is not finite")
    return [float(v) for v in values]


class EpisodeDataset:
    """A loaded, validated episode file; scenes and goal fields are loaded once and cached."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.root = self.path.parent
        data = _read_json_gz(self.path)
        if not isinstance(data, dict) or not isinstance(data.get("episodes"), list):
            raise EdgeNavError(f"{self.path}: not an ObjectNav episode file (no 'episodes' list)")
        self.goals_by_category: dict[str, list[dict]] = data.get("goals_by_category") or {}
        self._scenes: dict[str, Scene] = {}
        self._grids: dict[str, NavGrid] = {}
        self._fields: dict[tuple[str, int], GoalField] = {}
        self._checked_goals: set[str] = set()
        self.episodes = [self._episode(i, e) for i, e in enumerate(data["episodes"])]

    def _fail(self, eid, message: str) -> EdgeNavError:
        return EdgeNavError(f"{self.path}: episode {eid}: {message}")

    def _episode(self, i: int, raw) -> Episode:
        eid = raw.get("episode_id", f"#{i}") if isinstance(raw, dict) else f"#{i}"
        if not isinstance(raw, dict):
            raise self._fail(eid, "not a JSON object")
        missing = [k for k in _EPISODE_KEYS if k not in raw]
        if missing:
            raise self._fail(eid, f"missing key(s) {', '.join(missing)}")
        texts = ("episode_id", "scene_id", "object_category")
        wrong = [k for k in texts if not isinstance(raw[k], str)]
        if wrong:
            raise self._fail(eid, f"{wrong[0]} must be a string, got {raw[wrong[0]]!r}")
        ep = Episode(**{k: raw[k] for k in _EPISODE_KEYS}, info=raw.get("info") or {})
        if ep.object_category not in CATEGORY_ID:
            raise self._fail(
                eid,
                f"unknown object category {ep.object_category!r} "
                f"(known: {', '.join(GOAL_CATEGORIES)})",
            )
        try:
            x, _, z = finite_numbers(ep.start_position, 3, "start_position")
            _, qy, _, qw = finite_numbers(ep.start_rotation, 4, "start_rotation [x, y, z, w]")
            if qy == qw == 0.0:
                raise ValueError("start_rotation has no yaw (y = w = 0)")
        except ValueError as e:
            raise self._fail(eid, f"bad start position/rotation ({e})") from None
        try:
            scene = self.scene(ep.scene_id)
        except EdgeNavError as e:
            raise self._fail(eid, str(e)) from None
        if not scene.is_navigable(x, z):
            raise self._fail(
                eid, f"start position [{x:.3f}, {z:.3f}] is off the navmesh of {ep.scene_id}"
            )
        if self._goal_key(ep) not in self.goals_by_category:
            raise self._fail(eid, f"no goals {self._goal_key(ep)!r} in goals_by_category")
        self._check_goals(eid, self._goal_key(ep))
        return ep

    def _check_goals(self, eid, key: str) -> None:
        """Every view point of the goals under ``key`` has a finite position (checked once)."""
        if key in self._checked_goals:
            return
        try:
            for goal in self.goals_by_category[key]:
                for vp in goal["view_points"]:
                    finite_numbers(vp["agent_state"]["position"], 3, "view point position")
        except (KeyError, TypeError, ValueError) as e:
            raise self._fail(eid, f"goals {key!r}: bad view point ({e})") from None
        self._checked_goals.add(key)

    @staticmethod
    def _goal_key(ep: Episode) -> str:
        return f"{os.path.basename(ep.scene_id)}_{ep.object_category}"

    def scene(self, scene_id: str) -> Scene:
        if scene_id not in self._scenes:
            path = self.root / scene_id
            if not path.is_file():
                raise EdgeNavError(f"scene file {path} not found")
            self._scenes[scene_id] = Scene.load(path)
        return self._scenes[scene_id]

    def grid(self, scene_id: str) -> NavGrid:
        if scene_id not in self._grids:
            self._grids[scene_id] = NavGrid(self.scene(scene_id))
        return self._grids[scene_id]

    def goal_field(self, ep: Episode) -> GoalField:
        """Geodesic field seeded at the episode file's view points for the episode's goal."""
        key = (ep.scene_id, ep.category)
        if key not in self._fields:
            scene = self.scene(ep.scene_id)
            goals = self.goals_by_category[self._goal_key(ep)]
            try:
                vps = goal_view_points(scene, goals)
            except (KeyError, TypeError, ValueError, IndexError) as e:
                raise self._fail(ep.episode_id, f"bad goal view points ({e})") from None
            self._fields[key] = self.grid(ep.scene_id).goal_field(ep.category, vps)
        return self._fields[key]

    def __len__(self) -> int:
        return len(self.episodes)


def _read_json_gz(path: Path):
    try:
        with gzip.open(path, "rt", encoding="utf-8") as f:
            return json.load(f)
    except FileNotFoundError:
        raise EdgeNavError(f"{path}: episode file not found") from None
    except (OSError, EOFError, ValueError) as e:  # bad gzip, truncated, bad JSON / UTF-8
        raise EdgeNavError(f"{path}: corrupt episode file ({type(e).__name__}: {e})") from None


def load_episodes(path: str | Path) -> EpisodeDataset:
    return EpisodeDataset(path)


# ---- running one episode (world only: motion + measures, no sensors) ------------------------
class EpisodeSim:
    """State of one ObjectNav episode: pose, step count, STOP, collisions and measures.

    ``step`` applies a Habitat action (STOP ends the episode; every action counts towards
    ``max_steps``); sensors are the gym env's business, this is the per-step world work.
    """

    def __init__(self, scene: Scene, field: GoalField, episode: Episode, max_steps: int = 500):
        self.scene, self.field, self.episode, self.max_steps = scene, field, episode, max_steps
        self.measurements = Measurements()
        self.reset()

    def reset(self) -> None:
        x, _, z = self.episode.start_position
        self.position = (float(x), float(z))
        self.yaw = self.episode.start_yaw
        self.is_stop_called = False
        self.collided = False
        self.steps = 0
        self.measurements.reset(self)

    @property
    def done(self) -> bool:
        return self.is_stop_called or self.steps >= self.max_steps

    def distance_to_goal(self) -> float:
        return distance_at(self.field.distance, self.scene, *self.position)

    def step(self, action: int) -> bool:
        """Apply one action; returns ``collided``."""
        if self.done:
            raise EdgeNavError(f"episode {self.episode.episode_id}: step() after the episode ended")
        if action not in (STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT):
            raise EdgeNavError(f"episode {self.episode.episode_id}: unknown action {action!r}")
        self.collided = False
        if action == STOP:
            self.is_stop_called = True
        elif action == MOVE_FORWARD:
            x, z, self.collided = move_forward(self.scene, *self.position, self.yaw)
            self.position = (x, z)
        else:
            self.yaw = turn(self.yaw, action)
        self.steps += 1
        self.measurements.update(self)
        return self.collided

    @property
    def metrics(self) -> dict[str, float]:
        return self.measurements.as_dict()
