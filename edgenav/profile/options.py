"""The command-line options ``edgenav profile`` and ``edgenav sweep`` share, and their checks.

Every bad value is a one-line error (exit status 2) before any work starts.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from edgenav.env.benchmark import DEFAULT_FAMILY
from edgenav.errors import EdgeNavError
from edgenav.profile.spec import DEFAULT_SEEDS, TARGET_ARCH, TARGET_PROFILE, EmuSpec
from edgenav.profile.summary import Budget
from orin_emu.runtime import NF4_KERNELS, RUNTIMES

# per seed, one unit a variant: `edgenav profile --json` took 5.6 min here (retrained LAM, 7B
# exports already cached; at 40 it would be ~11 min, most episodes still run all 500 steps)
DEFAULT_EPISODES = 20
DEFAULT_WORKERS = min(2, os.cpu_count() or 1)  # this machine's two cores
MAX_EPISODES = 1000  # the paper's count
ARCHS = (TARGET_ARCH, "nano")  # the export scales: weightless 7B, the trained nano


def _seeds(text: str) -> tuple[int, ...]:
    try:
        seeds = tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated integers, got {text!r}"
        ) from None
    if not seeds or any(s < 0 for s in seeds) or len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"{text!r}: distinct integers >= 0")
    return seeds


def add_arguments(p: argparse.ArgumentParser, episodes: int = DEFAULT_EPISODES) -> None:
    from edgenav.env.floorplan import FAMILIES

    nav = p.add_argument_group("navigation")
    nav.add_argument(
        "--checkpoint",
        type=Path,
        default=None,
        help="trained LAM folder (default: the shipped one)",
    )
    nav.add_argument(
        "--episodes",
        type=int,
        default=episodes,
        help=f"test episodes per seed, 1..{MAX_EPISODES} (default: %(default)s)",
    )
    nav.add_argument(
        "--seeds",
        type=_seeds,
        default=DEFAULT_SEEDS,
        help="benchmark seeds, e.g. 11,12,13: each its own unseen scenes (default: 11)",
    )
    nav.add_argument(
        "--family",
        choices=list(FAMILIES),
        default=DEFAULT_FAMILY,
        help="scene family (default: %(default)s, the trained one)",
    )
    emu = p.add_argument_group("emulated device")
    emu.add_argument(
        "--arch",
        choices=ARCHS,
        default=TARGET_ARCH,
        help="architecture priced (the nano is always priced too)",
    )
    emu.add_argument("--profile", default=TARGET_PROFILE, help="Jetson profile name or .toml")
    emu.add_argument("--power-mode", default=None, help="nvpmodel mode (default: profile's)")
    emu.add_argument("--runtime", choices=RUNTIMES.names(), default="tensorrt")
    emu.add_argument("--cpu-load", type=float, default=0.0, help="background CPU load 0..1")
    emu.add_argument("--nf4-kernel", choices=NF4_KERNELS, default="bnb")
    budget = p.add_argument_group("edge budgets")
    budget.add_argument("--memory-gb", type=float, default=Budget.memory_gb)
    budget.add_argument(
        "--latency-ms",
        type=float,
        default=Budget.latency_ms,
        help="mean step latency budget (default: %(default)s)",
    )
    run = p.add_argument_group("running")
    run.add_argument(
        "--workers",
        type=int,
        default=DEFAULT_WORKERS,
        help="local worker processes; 1: this process (default: %(default)s)",
    )
    run.add_argument("--scheduler", default=None, help="dask.distributed scheduler address")
    run.add_argument("--resume", action="store_true", help="keep the run's finished units")
    run.add_argument("--results", type=Path, default=Path("results"), help="results root")
    run.add_argument("--run-id", default=None, help="results folder name (default: by settings)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def base_from(args: argparse.Namespace):
    """The study's ``Base`` from parsed arguments (every value checked)."""
    from edgenav.profile.pricing import sim_config
    from edgenav.profile.spec import EvalSpec, folder_id
    from edgenav.profile.studies import Base

    if not 1 <= args.episodes <= MAX_EPISODES:
        raise EdgeNavError(f"--episodes {args.episodes}: must be in 1..{MAX_EPISODES}")
    for flag, value in (("--memory-gb", args.memory_gb), ("--latency-ms", args.latency_ms)):
        if not value > 0:
            raise EdgeNavError(f"{flag} {value}: must be > 0")
    if args.workers < 0:
        raise EdgeNavError(f"--workers {args.workers}: must be >= 0")
    if args.run_id is not None and (not args.run_id or "/" in args.run_id):
        raise EdgeNavError(f"--run-id {args.run_id!r}: a folder name (no '/')")
    emu = EmuSpec(
        arch=args.arch,
        profile=str(args.profile),
        power_mode=args.power_mode,
        runtime=args.runtime,
        cpu_load=args.cpu_load,
        nf4_kernel=args.nf4_kernel,
    )
    sim_config(emu, args.seeds[0])  # profile, power mode and load: one-line errors now
    root = _checkpoint(args.checkpoint)
    spec = EvalSpec("edgenav-qe", str(root), folder_id(root), args.family, args.episodes)
    return Base(spec, emu, args.seeds, Budget(args.memory_gb, args.latency_ms))


def _checkpoint(path: Path | None) -> Path:
    from edgenav.model.trained import TrainedLAM

    return TrainedLAM.open(path).root.resolve()


def run_command(study, args: argparse.Namespace, **extra) -> int:
    """Run ``study`` as the command line says; print its table (or the JSON object)."""
    from edgenav.profile.execute import make_executor
    from edgenav.profile.studies import console, run

    base = base_from(args)
    executor = make_executor(args.workers, args.scheduler)
    try:
        outcome = run(study, base, executor, args.results, args.resume, args.run_id)
    finally:
        executor.close()
    print(contract(outcome, base, **extra) if args.json else console(study, base, outcome))
    return 0


def contract(outcome, base, **extra) -> str:
    """The ``--json`` object: rows, then the run's device, episodes, seeds and folder. A sweep
    (``extra`` names it) adds each row's swept parameters."""
    from edgenav.profile.summary import json_row

    mode = outcome.rows[0]["cost"][outcome.rows[0]["target"]]["power_mode"]
    params = (lambda r: {"params": r["params"]}) if extra else (lambda r: {})
    return json.dumps(
        {
            **extra,
            "variants": [json_row(r) | params(r) for r in outcome.rows],
            "profile": base.emu.profile,
            "power_mode": mode,
            "arch": base.emu.arch,
            "episodes": base.eval.episodes,
            "seeds": list(base.seeds),
            "results_dir": str(outcome.store.root),
        }
    )
