"""ObjectNav env speed: steps/s with RGB-D + semantics at 160x120 on one core, and render ms.

One generated scene per family (cached in a temp folder per run), a seeded stream of
MOVE_FORWARD / TURN_LEFT / TURN_RIGHT actions (no STOP, so episodes run to the step limit and
then reset), the process pinned to one CPU. Counts env.step() only (motion, collision, measures,
raycast of rgb + depth + semantic, gps/compass), not resets. Prints wall-clock figures and the
same figures in process CPU time, which is what one core delivers when the machine is shared.

    .venv/bin/python benchmarks/bench_env.py [--steps 3000] [--width 160 --height 120]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

import numpy as np

from edgenav.env.episodes import generate_dataset
from edgenav.env.gym_env import EnvConfig, ObjectNavEnv
from edgenav.env.render import CameraConfig
from edgenav.env.scene import MOVE_FORWARD, TURN_LEFT, TURN_RIGHT

TARGET_STEPS_PER_S = 500  # issue: >= 500 env steps/s at 160x120 on one core


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--width", type=int, default=160)
    ap.add_argument("--height", type=int, default=120)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})  # one core

    with tempfile.TemporaryDirectory() as tmp:
        families = ("apartment", "house", "office", "cluttered")
        paths = generate_dataset(tmp, families, {"test": 1}, episodes_per_scene=5, seed=args.seed)
        cam = CameraConfig(width=args.width, height=args.height)
        env = ObjectNavEnv(paths["test"], EnvConfig(camera=cam))
        rng = np.random.default_rng(args.seed)
        actions = rng.choice([MOVE_FORWARD, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT], args.steps)
        for ep in env.dataset.episodes:  # warm the per-scene caches (scene, field, raycaster)
            env.reset(options={"episode": ep})
        env.reset(seed=args.seed)
        env.reset_timers()
        frame_ms, wall, cpu = [], 0.0, 0.0
        for a in actions:
            w0, c0 = time.perf_counter(), time.process_time()
            _, _, term, trunc, _ = env.step(int(a))
            wall += time.perf_counter() - w0
            cpu += time.process_time() - c0
            if term or trunc:
                env.reset()
        timing = env.timing()
        # Render alone at random poses of the last scene, for a per-frame distribution.
        caster = env.caster(env.sim.episode.scene_id)
        scene = env.sim.scene
        cells = np.argwhere(scene.navigable)[rng.integers(0, int(scene.navigable.sum()), 500)]
        xs, zs = scene.cell_to_world(cells[:, 0], cells[:, 1])
        for x, z, yaw in zip(xs, zs, rng.uniform(-np.pi, np.pi, 500), strict=True):
            t0 = time.perf_counter()
            caster.render(x, z, yaw)
            frame_ms.append(1e3 * (time.perf_counter() - t0))

    result = {
        "resolution": f"{args.width}x{args.height}",
        "steps": args.steps,
        "steps_per_s_wall": args.steps / wall,
        "steps_per_s_cpu": args.steps / cpu,
        "render_ms_mean": timing["render_ms_mean"],
        "render_ms_median_random_poses": float(np.median(frame_ms)),
        "target_steps_per_s": TARGET_STEPS_PER_S,
        "load_avg_1min": os.getloadavg()[0],
    }
    if args.json:
        print(json.dumps(result))
        return
    print(f"ObjectNav env, RGB-D + semantic at {result['resolution']}, one core")
    print(f"  env steps/s (wall): {result['steps_per_s_wall']:8.1f}")
    print(f"  env steps/s (cpu) : {result['steps_per_s_cpu']:8.1f}  target >= {TARGET_STEPS_PER_S}")
    print(f"  render ms mean (in env): {result['render_ms_mean']:.3f}")
    print(f"  render ms median (random poses): {result['render_ms_median_random_poses']:.3f}")
    print(f"  load average (1 min) while measuring: {result['load_avg_1min']:.2f}")


if __name__ == "__main__":
    main()
