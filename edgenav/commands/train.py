"""``edgenav train``: DAgger imitation (stage 1), QLoRA (stage 2) and the val calibrations,
written as a trained LAM folder that ``edgenav eval`` and ``edgenav profile`` read.

    edgenav train --seed 0 --out runs/lam-seed0             # the full pipeline
    edgenav train --seed 0 --out runs/lam-seed0 --resume    # continue a killed run
    edgenav train --tiny --out runs/tiny                    # a few hundred steps (tests)

Intermediate state (round buffers, checkpoints with optimizer state, curves.csv) lives in
``--work`` (default: OUT/work); the trained folder keeps only what evaluation needs.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train the navigation LAM and calibrate its exits",
                       description=__doc__.split("\n\n")[0],
                       formatter_class=argparse.RawDescriptionHelpFormatter,
                       epilog=__doc__.split("\n\n", 1)[1])  # fmt: skip
    p.add_argument("--seed", type=int, default=0, help="init, data and scenes (default: 0)")
    p.add_argument("--out", type=Path, required=True, help="trained LAM folder to write")
    p.add_argument("--work", type=Path, default=None, help="intermediate state (OUT/work)")
    p.add_argument("--resume", action="store_true", help="continue from the work folder")
    from edgenav.env.gym_env import EXPERTS

    p.add_argument("--expert", choices=list(EXPERTS), default="frontier",
                   help="the expert imitated (default: %(default)s)")  # fmt: skip
    p.add_argument("--family", default=None, help="scene family (default: apartment)")
    p.add_argument("--tiny", action="store_true",
                   help="a minutes-long run: 2 rounds x 40 episodes, 150 + 100 steps")  # fmt: skip
    p.add_argument("--threads", type=int, default=2, help="torch threads (default: 2)")
    p.set_defaults(func=run)


def tiny_plan(**kw):
    from edgenav.train.imitation import OptimConfig
    from edgenav.train.pipeline import TrainPlan

    small = OptimConfig(batch=64, warmup=20, log_every=25)
    return TrainPlan(betas=(1.0, 0.5), episodes_per_round=40, steps=(150, 100),
                     stage2_steps=60, val_episodes=16, calib_samples=32, num_envs=16,
                     sizes={"train": (8, 10), "val": (2, 8)},
                     optim=small, stage2_optim=OptimConfig(lr=1e-3, batch=64, warmup=10,
                                                           log_every=25), **kw)  # fmt: skip


def run(args: argparse.Namespace) -> int:
    import time

    import torch

    from edgenav.env.benchmark import DEFAULT_FAMILY
    from edgenav.errors import EdgeNavError
    from edgenav.train.pipeline import Pipeline, TrainPlan

    if args.threads < 1:
        raise EdgeNavError(f"--threads {args.threads}: must be >= 1")
    torch.set_num_threads(args.threads)
    kw = {"seed": args.seed, "family": args.family or DEFAULT_FAMILY, "expert": args.expert}
    plan = tiny_plan(**kw) if args.tiny else TrainPlan(**kw)
    work = args.work or args.out / "work"
    t0 = time.perf_counter()
    path = Pipeline(plan, args.out, work, resume=args.resume).run()
    print(f"{path} ({time.perf_counter() - t0:.0f} s this run)")
    return 0
