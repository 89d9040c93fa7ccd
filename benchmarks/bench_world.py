"""World figures: oracle SR/SPL on generated test episodes, geodesic error vs exact distances,
generation time per scene, per-step world cost (motion + distance lookup).

    .venv/bin/python benchmarks/bench_world.py [--episodes 500] [--seed 0] [--json]
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from edgenav.env.episodes import EpisodeSim, generate_dataset, load_episodes
from edgenav.env.expert import run_expert
from edgenav.env.floorplan import FAMILIES, generate_scene
from edgenav.env.geodesic import NavGrid, distance_at
from edgenav.env.scene import GOAL_CATEGORIES, Scene, move_forward


def open_room_error(width_m: float = 12.0, depth_m: float = 10.0) -> dict[str, float]:
    """Relative error of the field vs the straight-line distance (>= 1 m) in an empty room."""
    occ = np.zeros((round(depth_m / 0.05), round(width_m / 0.05)), bool)
    occ[:2], occ[-2:], occ[:, :2], occ[:, -2:] = True, True, True, True
    s = Scene("open", "bench", (0.0, 0.0), occ, np.zeros((0, 4)), [], np.zeros((0, 2)), [], [])
    grid = NavGrid(s)
    errs = []
    for src in ((width_m / 2 + 0.025, depth_m / 2 + 0.025), (0.725, 0.725)):
        field, _ = grid.distance_field(np.array([s.world_to_cell(*src)]))
        rr, cc = np.nonzero(s.navigable)
        x, z = s.cell_to_world(rr, cc)
        exact = np.hypot(x - src[0], z - src[1])
        far = exact >= 1.0
        errs.append((field[rr, cc][far] - exact[far]) / exact[far])
    e = np.concatenate(errs)
    return {"mean_pct": 100 * float(e.mean()), "max_pct": 100 * float(e.max())}


def generation_time(n: int = 3) -> dict[str, float]:
    """Seconds per scene: floorplan + view points + the six goal fields."""
    out = {}
    for fam in FAMILIES:
        t = time.perf_counter()
        for seed in range(n):
            s = generate_scene(fam, 1000 + seed)
            grid = NavGrid(s)
            for cat in range(len(GOAL_CATEGORIES)):
                grid.goal_field(cat)
        out[fam] = (time.perf_counter() - t) / n
    return out


def step_cost(ds, n: int = 20000) -> dict[str, float]:
    ep = ds.episodes[0]
    scene, field = ds.scene(ep.scene_id), ds.goal_field(ep)
    x, _, z = ep.start_position
    t = time.perf_counter()
    for k in range(n):
        move_forward(scene, x, z, k * 0.1)
    move_us = (time.perf_counter() - t) / n * 1e6
    t = time.perf_counter()
    for k in range(n):
        distance_at(field.distance, scene, x + 0.01 * (k % 7), z)
    return {"move_forward_us": move_us, "distance_lookup_us": (time.perf_counter() - t) / n * 1e6}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=500)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    per_scene = 42
    n_scenes = math.ceil(args.episodes / per_scene / len(FAMILIES))
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        paths = generate_dataset(
            Path(tmp), tuple(FAMILIES), {"test": n_scenes}, per_scene, args.seed
        )
        gen_s = time.perf_counter() - t
        ds = load_episodes(paths["test"])
        episodes = ds.episodes[: args.episodes]
        t = time.perf_counter()
        results = [
            run_expert(EpisodeSim(ds.scene(e.scene_id), ds.goal_field(e), e))
            for e in tqdm(episodes, desc="expert", disable=None)
        ]
        expert_s = time.perf_counter() - t
        steps = sum(m["num_steps"] for m in results)
        figures = {
            "episodes": len(results),
            "scenes": len({e.scene_id for e in episodes}),
            "oracle_success_rate": float(np.mean([m["success"] for m in results])),
            "oracle_spl": float(np.mean([m["spl"] for m in results])),
            "oracle_soft_spl": float(np.mean([m["soft_spl"] for m in results])),
            "oracle_steps_mean": steps / len(results),
            "oracle_collisions_mean": float(np.mean([m["collisions"] for m in results])),
            "geodesic_mean_m": float(np.mean([e.info["geodesic_distance"] for e in episodes])),
            "expert_steps_per_s": steps / expert_s,
            "dataset_generation_s_per_scene": gen_s / (n_scenes * len(FAMILIES)),
            "scene_generation_s": generation_time(),
            "open_room_geodesic_error": open_room_error(),
            **step_cost(ds),
        }
    if args.json:
        print(json.dumps(figures, indent=2))
    else:
        for k, v in figures.items():
            print(f"{k:34s} {v}")


if __name__ == "__main__":
    main()
