"""Episodes: Habitat start rules, ObjectNav v1 gzipped JSON round trip, disjoint splits,
one-line errors naming file and episode for every bad input, expert and random agents."""

import gzip
import json
import math

import numpy as np
import pytest

from edgenav.env.episodes import (
    GEO_EUCLID_RATIO,
    MIN_ISLAND_RADIUS_M,
    EpisodeSim,
    generate_dataset,
    load_episodes,
)
from edgenav.env.expert import run_expert
from edgenav.env.geodesic import distance_at
from edgenav.env.scene import GOAL_CATEGORIES
from edgenav.errors import EdgeNavError

FAMILIES = ("apartment", "house", "office", "cluttered")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("objectnav")
    paths = generate_dataset(
        out, FAMILIES, {"train": 1, "val": 1, "test": 1}, episodes_per_scene=16, seed=5
    )
    return out, paths


def _raw(path):
    with gzip.open(path, "rt") as f:
        return json.load(f)


def test_layout_splits_and_round_trip(dataset):
    out, paths = dataset
    scene_sets = {}
    for split, path in paths.items():
        raw = _raw(path)
        assert set(raw) >= {"goals_by_category", "episodes", "category_to_task_category_id"}
        ds = load_episodes(path)
        assert len(ds) == len(raw["episodes"]) >= 60
        for ep, r in zip(ds.episodes, raw["episodes"], strict=True):
            assert set(r) == {
                "episode_id",
                "scene_id",
                "start_position",
                "start_rotation",
                "object_category",
                "info",
            }
            assert set(r["info"]) == {
                "geodesic_distance",
                "euclidean_distance",
                "closest_goal_object_id",
            }
            assert (ep.episode_id, ep.scene_id, ep.start_position, ep.object_category) == (
                r["episode_id"],
                r["scene_id"],
                r["start_position"],
                r["object_category"],
            )
        for key, goals in raw["goals_by_category"].items():
            scene_file, category = (
                key.rsplit("_", 1)
                if "tv_monitor" not in key
                else (key[: -len("_tv_monitor")], "tv_monitor")
            )
            assert scene_file.endswith(".npz") and category in GOAL_CATEGORIES
            for g in goals:
                assert g["object_category"] == category and g["view_points"]
                assert set(g["view_points"][0]["agent_state"]) == {"position", "rotation"}
        scene_sets[split] = {e["scene_id"] for e in raw["episodes"]}
    assert not (scene_sets["train"] & scene_sets["val"]) and not (
        scene_sets["val"] & scene_sets["test"]
    )
    assert not (scene_sets["train"] & scene_sets["test"])
    # Same seed, same bytes.
    again = generate_dataset(out / "again", ("apartment",), {"test": 1}, 16, seed=5)
    first = generate_dataset(out / "first", ("apartment",), {"test": 1}, 16, seed=5)
    assert again["test"].read_bytes() == first["test"].read_bytes()


def test_episodes_satisfy_habitat_start_rules(dataset):
    _, paths = dataset
    ds = load_episodes(paths["test"])
    cats = set()
    for ep in ds.episodes:
        scene, grid, field = ds.scene(ep.scene_id), ds.grid(ep.scene_id), ds.goal_field(ep)
        x, y, z = ep.start_position
        assert y == 0.0 and scene.is_navigable(x, z)
        assert grid.island_radius[scene.islands[scene.world_to_cell(x, z)]] >= MIN_ISLAND_RADIUS_M
        geo = distance_at(field.distance, scene, x, z)
        assert geo == pytest.approx(ep.info["geodesic_distance"], abs=1e-4)
        assert 1.0 <= geo <= 30.0
        ratio = geo / ep.info["euclidean_distance"]
        assert ratio > 0.98  # below 1.05 only with probability 20 (ratio - 0.98)^2
        q = ep.start_rotation
        assert q[0] == q[2] == 0.0 and math.isclose(np.linalg.norm(q), 1.0)
        assert ep.info["closest_goal_object_id"] in field.view_points
        cats.add(ep.object_category)
    ratios = [e.info["geodesic_distance"] / e.info["euclidean_distance"] for e in ds.episodes]
    assert np.mean(np.array(ratios) >= GEO_EUCLID_RATIO) > 0.5
    assert len(cats) >= 5


def _rewrite(src, dst, edit):
    raw = _raw(src)
    edit(raw)
    with gzip.open(dst, "wt") as f:
        json.dump(raw, f)
    return dst


def _set(key, value):
    def edit(raw):
        raw["episodes"][3][key] = value

    return edit


def _nan_view_points(raw):
    """A NaN view point among the goals of episode 3 (the first episode that uses them)."""
    ep = raw["episodes"][3]
    key = f"{ep['scene_id'].rsplit('/', 1)[-1]}_{ep['object_category']}"
    used_before = {f"{e['scene_id'].rsplit('/', 1)[-1]}_{e['object_category']}"
                   for e in raw["episodes"][:3]}  # fmt: skip
    assert key not in used_before, "the fixture's episode 3 shares its goals with an earlier one"
    raw["goals_by_category"][key][0]["view_points"][0]["agent_state"]["position"][0] = math.nan


@pytest.mark.parametrize(
    "name, make, pattern",
    [
        ("garbage", lambda p, d: d.write_bytes(b"not a gzip file at all"), "corrupt episode file"),
        (
            "truncated",
            lambda p, d: d.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 2]),
            "corrupt episode file",
        ),
        (
            "badjson",
            lambda p, d: d.write_bytes(gzip.compress(b'{"episodes": [1, 2')),
            "corrupt episode file",
        ),
        (
            "unknown",
            lambda p, d: _rewrite(p, d, _set("object_category", "piano")),
            "episode .*: unknown object category 'piano'",
        ),
        (
            "offmesh",
            lambda p, d: _rewrite(p, d, _set("start_position", [-50.0, 0.0, 3.0])),
            "episode .*: start position .* is off the navmesh",
        ),
        (
            "noscene",
            lambda p, d: _rewrite(p, d, _set("scene_id", "scenes/gone.npz")),
            "episode .*: scene file .*gone.npz not found",
        ),
        (
            "nokey",
            lambda p, d: _rewrite(p, d, lambda r: r["episodes"][3].pop("start_rotation")),
            "episode .*: missing key",
        ),
        *(
            (
                f"start-{name}",
                lambda p, d, v=value: _rewrite(p, d, _set("start_position", v)),
                "episode .*: bad start position/rotation .*start_position",
            )
            for name, value in (
                ("nan", [float("nan"), 0.0, 1.0]),
                ("inf", [1.0, 0.0, math.inf]),
                ("bool", [True, 0.0, 1.0]),
            )
        ),
        *(
            (
                f"rotation-{name}",
                lambda p, d, v=value: _rewrite(p, d, _set("start_rotation", v)),
                "episode .*: bad start position/rotation .*start_rotation",
            )
            for name, value in (
                ("nan", [0.0, float("nan"), 0.0, 1.0]),
                ("inf", [0.0, 1.0, 0.0, -math.inf]),
                ("zero", [0.0] * 4),
            )
        ),
        (
            "viewpoint-nan",
            lambda p, d: _rewrite(p, d, _nan_view_points),
            "episode .*: goals .*: bad view point .*not finite",
        ),
    ],
)
def test_bad_episode_files_fail_with_file_and_episode(dataset, name, make, pattern):
    out, paths = dataset
    bad = out / f"bad_{name}.json.gz"
    make(paths["val"], bad)
    with pytest.raises(EdgeNavError, match=pattern) as err:
        load_episodes(bad)
    msg = str(err.value)
    assert "\n" not in msg and str(bad) in msg
    if pattern.startswith("episode "):
        assert _raw(paths["val"])["episodes"][3]["episode_id"] in msg


def test_corrupt_scene_file_names_scene_and_episode(dataset):
    out, paths = dataset
    raw = _raw(paths["val"])
    scene_id = raw["episodes"][0]["scene_id"]
    (out / "broken").mkdir()
    (out / "broken" / "scenes").mkdir()
    (out / "broken" / scene_id).write_bytes(b"PK\x03\x04 garbage")
    path = _rewrite(paths["val"], out / "broken" / "val.json.gz", lambda r: None)
    with pytest.raises(
        EdgeNavError, match=f"episode {raw['episodes'][0]['episode_id']}.*corrupt scene"
    ):
        load_episodes(path)


def test_expert_succeeds_and_random_agent_does_not(dataset):
    _, paths = dataset
    ds = load_episodes(paths["test"])
    expert = [
        run_expert(EpisodeSim(ds.scene(e.scene_id), ds.goal_field(e), e)) for e in ds.episodes
    ]
    sr = np.mean([m["success"] for m in expert])
    spl = np.mean([m["spl"] for m in expert])
    assert len(expert) >= 60 and sr >= 0.97 and spl >= 0.85, (sr, spl)
    rng = np.random.default_rng(0)
    random_sr = []
    for e in ds.episodes[:30]:
        sim = EpisodeSim(ds.scene(e.scene_id), ds.goal_field(e), e)
        while not sim.done:
            sim.step(int(rng.integers(4)))
        random_sr.append(sim.metrics["success"])
    assert np.mean(random_sr) <= 0.1
