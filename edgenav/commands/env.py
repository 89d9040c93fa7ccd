"""``edgenav env``: generate ObjectNav data, benchmark an agent, render an episode.

    edgenav env generate --out DIR [--families apartment,house] [--scenes 3] [--episodes 50]
    edgenav env bench --agent oracle|random --episodes N [--split test] [--seed S]
                      [--data DIR] --json
    edgenav env render --episode ID|INDEX --out PATH [--agent oracle] [--data DIR]

``--data`` (or ``--dataset``) is the folder ``env generate --out`` wrote. Without it, bench
and render use a default dataset generated once into the cache
(``$EDGENAV_CACHE`` or ``~/.cache/edgenav``), keyed by seed, so the same seed gives the same
episodes and numbers.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from edgenav.commands.args import comma_list, seed
from edgenav.errors import EdgeNavError
from edgenav.paths import cache_dir, output_file, output_folder

AGENTS = ("oracle", "random")
DEFAULT_SCENES = {"test": 3, "val": 2, "train": 8}  # per family (episodes.generate_dataset)
DEFAULT_EPISODES_PER_SCENE = 50


def register(sub) -> None:
    p = sub.add_parser("env", help="ObjectNav environment: generate, bench, render")
    env_sub = p.add_subparsers(dest="env_command", required=True, parser_class=type(p))

    g = env_sub.add_parser("generate", help="procedural scenes + ObjectNav v1 episodes")
    g.add_argument("--out", required=True, type=Path, help="output folder")
    g.add_argument(
        "--families",
        type=comma_list(str, "family names"),
        default="apartment,house,office,cluttered",
    )
    g.add_argument("--scenes", default=None, help="scenes per family: N or train=8,val=2,test=3")
    g.add_argument("--episodes", type=int, default=DEFAULT_EPISODES_PER_SCENE, help="per scene")
    g.add_argument("--seed", type=seed, default=0)
    g.set_defaults(func=cmd_generate)

    b = env_sub.add_parser("bench", help="run an agent on episodes and report Habitat metrics")
    _common(b)
    b.add_argument("--episodes", type=int, default=50, help="number of episodes to run")
    b.add_argument("--json", action="store_true", help="print one JSON object")
    b.set_defaults(func=cmd_bench)

    r = env_sub.add_parser("render", help="top-down map PNG + episode GIF")
    _common(r)
    r.add_argument(
        "--episode",
        required=True,
        help="episode id (e.g. test-apartment-000:3) or a plain index into the split",
    )
    r.add_argument("--out", required=True, type=Path, help="PATH(.gif|.png): writes both")
    r.set_defaults(func=cmd_render)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--agent", choices=AGENTS, default="oracle")
    p.add_argument("--split", default="test", choices=("train", "val", "test"))
    p.add_argument("--seed", type=seed, default=0)
    p.add_argument(
        "--data",
        "--dataset",
        type=Path,
        default=None,
        help="dataset folder that `env generate --out` wrote (default: a cached one)",
    )


def _parse_scenes(text: str | None) -> dict[str, int] | None:
    """N (every split) or split=N pairs; each count >= 1 (leave a split out to skip it)."""
    if text is None:
        return None
    try:
        if "=" not in text:
            counts = {split: int(text) for split in DEFAULT_SCENES}
        else:
            pairs = (item.split("=") for item in text.split(","))
            counts = {k.strip(): int(v) for k, v in pairs}
    except ValueError:
        raise EdgeNavError(f"--scenes {text!r}: expected N or train=8,val=2,test=3") from None
    if any(n < 1 for n in counts.values()):
        raise EdgeNavError(f"--scenes {text!r}: counts must be >= 1 (leave a split out instead)")
    return counts


def cmd_generate(args) -> int:
    from edgenav.env.episodes import generate_dataset

    if args.episodes < 1:
        raise EdgeNavError(f"--episodes {args.episodes}: must be >= 1")
    scenes = _parse_scenes(args.scenes)
    paths = generate_dataset(output_folder(args.out), args.families, scenes, args.episodes,
                             seed=args.seed)  # fmt: skip
    for split, path in paths.items():
        print(f"{split}: {path}")
    return 0


def default_data(seed: int, split: str) -> Path:
    """The cached default dataset for ``seed`` (generated on first use, only ``split``)."""
    from edgenav.env.episodes import generate_dataset

    out = cache_dir("objectnav") / f"default-seed{seed}"
    if not (out / f"{split}.json.gz").is_file():
        generate_dataset(
            out,
            scenes_per_split={split: DEFAULT_SCENES[split]},
            episodes_per_scene=DEFAULT_EPISODES_PER_SCENE,
            seed=seed,
        )
    return out


def _load(args):
    from edgenav.env.gym_env import ObjectNavEnv

    data = args.data if args.data is not None else default_data(args.seed, args.split)
    if not data.is_dir():
        raise EdgeNavError(f"--data {data}: not a folder")
    return ObjectNavEnv(data / f"{args.split}.json.gz")


def _agent(name: str, env, seed: int):
    from edgenav.env.agents import OracleAgent, RandomAgent

    factories = {"oracle": lambda: OracleAgent(env), "random": lambda: RandomAgent(seed)}
    return factories[name]()


def cmd_bench(args) -> int:
    from edgenav.env.agents import evaluate

    if args.episodes < 1:
        raise EdgeNavError(f"--episodes {args.episodes}: must be >= 1")
    env = _load(args)
    episodes = env.dataset.episodes
    if args.episodes > len(episodes):
        raise EdgeNavError(
            f"--episodes {args.episodes}: {env.dataset.path} has only {len(episodes)} episodes"
        )
    rng = np.random.default_rng(args.seed)  # a seeded sample spread over all scenes
    chosen = [episodes[i] for i in sorted(rng.choice(len(episodes), args.episodes, False))]
    result = evaluate(_agent(args.agent, env, args.seed), env, chosen, seed=args.seed)
    result.update(agent=args.agent, split=args.split, seed=args.seed, data=str(env.dataset.root))
    if args.json:
        print(json.dumps(result, sort_keys=True))
    else:
        for key, value in result.items():
            print(f"{key:>18}: {value:.4f}" if isinstance(value, float) else f"{key:>18}: {value}")
    return 0


def pick_episode(dataset, text: str):
    """The episode ``--episode`` names: an id of the split's file, or a plain index into it
    (README examples say ``--episode 3``; ids carry their scene, ``test-apartment-000:3``)."""
    episodes = dataset.episodes
    by_id = {ep.episode_id: ep for ep in episodes}
    if text in by_id:
        return by_id[text]
    if text.isdigit():
        if int(text) < len(episodes):
            return episodes[int(text)]
        raise EdgeNavError(
            f"--episode {text}: {dataset.path} has {len(episodes)} episodes "
            f"(index 0..{len(episodes) - 1})"
        )
    raise EdgeNavError(
        f"--episode: no episode with id {text!r} in {dataset.path}; give an index "
        f"0..{len(episodes) - 1} or an id like {episodes[0].episode_id!r} "
        "(<split>-<family>-<scene>:<n>)"
    )


def cmd_render(args) -> int:
    from edgenav.env.viz import MapCanvas, episode_frames, save_map, save_video

    output_file(args.out)
    env = _load(args)
    agent = _agent(args.agent, env, args.seed)
    obs, _ = env.reset(options={"episode": pick_episode(env.dataset, args.episode)})
    agent.reset()
    sim = env.sim
    poses, rgbs, done = [(*sim.position, sim.yaw)], [obs["rgb"]], False
    while not done:
        obs, _, terminated, truncated, info = env.step(agent.act(obs)["action"])
        poses.append((*sim.position, sim.yaw))
        rgbs.append(obs["rgb"])
        done = terminated or truncated
    field = sim.field
    cells = np.concatenate([*field.view_points.values(), np.zeros((0, 2), np.int64)])
    vx, vz = sim.scene.cell_to_world(cells[:, 0], cells[:, 1])
    view_points = np.stack([vx, vz], axis=1)
    stem = args.out.with_suffix("") if args.out.suffix in (".gif", ".png") else args.out
    goals = list(field.view_points)
    path_xz = [p[:2] for p in poses]
    png = save_map(stem.with_suffix(".png"), sim.scene, path_xz, poses[-1][2], view_points, goals)
    canvas = MapCanvas(sim.scene, view_points, goals)
    gif = save_video(stem.with_suffix(".gif"), episode_frames(canvas, poses, rgbs))
    print(f"{png}\n{gif}")
    print(f"success={info['success']:.0f} spl={info['spl']:.3f} steps={info['steps']:.0f}")
    return 0
