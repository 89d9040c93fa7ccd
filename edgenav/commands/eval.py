"""``edgenav eval``: a variant (or the oracle / frontier expert / random agent) on benchmark
episodes, with Habitat's metrics, exit statistics and 95% intervals.

    edgenav eval --variant edgenav-qe --episodes 300 --split test --seed 11 --json
    edgenav eval --agent oracle --episodes 100 --split val
    edgenav eval --variant fp16 --episodes 50 --out runs/eval-fp16   # + per-step CSV, depth trace

The episodes are the first N of a seeded permutation of the split (``--seed`` also names the
scenes: the benchmark of that seed, generated into the cache on first use), so every variant
run with the same arguments plays the same episodes.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    from edgenav.model.evaluate import AGENT_KINDS
    from edgenav.model.variants import VARIANTS

    p = sub.add_parser("eval", help="evaluate a trained variant on ObjectNav episodes",
                       description=__doc__.split("\n\n")[0],
                       formatter_class=argparse.RawDescriptionHelpFormatter,
                       epilog=__doc__.split("\n\n", 1)[1])  # fmt: skip
    p.add_argument("--variant", choices=list(VARIANTS), default="edgenav-qe",
                   help="which of the seven variants (default: %(default)s)")  # fmt: skip
    p.add_argument("--agent", choices=AGENT_KINDS.names(), default="lam",
                   help="; ".join(f"{k.name}: {k.help}" for k in AGENT_KINDS))  # fmt: skip
    p.add_argument("--episodes", type=int, default=100, help="episodes (default: %(default)s)")
    p.add_argument("--split", choices=("train", "val", "test"), default="test")
    p.add_argument("--seed", type=int, default=11, help="benchmark seed (default: %(default)s)")
    p.add_argument("--family", default=None, help="scene family (default: the trained one)")
    p.add_argument("--checkpoint", type=Path, default=None,
                   help="trained LAM folder (default: the shipped one)")  # fmt: skip
    p.add_argument("--tau", type=float, default=None, help="override the calibrated tau (nats)")
    p.add_argument("--num-envs", type=int, default=32, help="parallel env slots")
    p.add_argument("--workers", type=int, default=2,
                   help="env processes stepping while the model acts (0: none)")  # fmt: skip
    p.add_argument("--out", type=Path, default=None, help="write per-episode/step tables here")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from edgenav.env.benchmark import DEFAULT_FAMILY, load_benchmark
    from edgenav.errors import EdgeNavError
    from edgenav.model.evaluate import (
        AGENT_KINDS,
        choose_episodes,
        evaluate,
        exit_breakdown,
        write_outputs,
    )
    from edgenav.model.trained import TrainedLAM

    if args.num_envs < 1:
        raise EdgeNavError(f"--num-envs {args.num_envs}: must be >= 1")
    if args.workers < 0:
        raise EdgeNavError(f"--workers {args.workers}: must be >= 0")
    family = args.family or DEFAULT_FAMILY
    dataset = load_benchmark(args.split, family, args.seed)
    episodes = choose_episodes(dataset, args.episodes, args.seed)
    lam = policy = None
    if AGENT_KINDS.get(args.agent).needs_model:
        trained = TrainedLAM.open(args.checkpoint)
        policy = trained.policy(args.variant, args.tau)
        lam = trained.model(args.variant)
    name = args.variant if lam is not None else args.agent
    result = evaluate(args.agent, episodes, dataset, lam=lam, policy=policy,
                      num_envs=args.num_envs, seed=args.seed, workers=args.workers,
                      desc=name)  # fmt: skip
    summary = {"variant": name, **result.summary(args.seed), "split": args.split,
               "seed": args.seed, "family": family}  # fmt: skip
    if lam is not None:
        summary["exit_breakdown"] = exit_breakdown(result)
        summary["tau"] = getattr(policy, "tau", None)
    if args.out is not None:
        write_outputs(result, args.out, summary)
    print(json.dumps(summary, sort_keys=True) if args.json else _table(summary))
    return 0


def _table(s: dict) -> str:
    lines = [f"{s['variant']} on {s['episodes']} {s['family']} {s['split']} episodes "
             f"(seed {s['seed']}, {s['steps']} steps, {s['steps_per_s']} steps/s)"]  # fmt: skip
    for key in ("success_rate", "spl", "soft_spl", "exit_ratio", "mean_exit_layer"):
        if key in s:
            lo, hi = s["ci95"][key]
            lines.append(f"  {key:>16}: {s[key]:.3f}  (95% CI {lo:.3f}-{hi:.3f})")
    for row in s.get("exit_breakdown", []):
        lines.append(
            f"  {row['context']:>24}: {row['steps']:6d} steps, exit ratio "
            f"{row['exit_ratio']:.2f}, mean exit layer {row['mean_exit_layer']:.1f}"
        )
    return "\n".join(lines)
